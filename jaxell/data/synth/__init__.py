"""Synthetic LINEMOD-like and room datasets: a JAX ray caster over analytic solids."""
