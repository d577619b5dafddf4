"""The synthetic renderer and generator, against analytic answers and jaxell's geometry."""

import json

import numpy as np
import pytest

from jaxell.data.bop import BopDataset, model_points, models_info
from jaxell.data.synth import objects as ob
from jaxell.data.synth import primitives as pr
from jaxell.data.synth import raycast as rc
from jaxell.data.synth import scenes
from jaxell.data.synth.__main__ import main as synth_main
from jaxell.geometry import (
    Ellipsoid,
    ellipse_from_box,
    ellipse_iou,
    ellipse_to_conic,
    project_ellipsoid,
)
from tests.data._helpers import look_at

W, H = 64, 48
K_SMALL = np.array([[60.0, 0.0, 31.5], [0.0, 60.0, 23.5], [0.0, 0.0, 1.0]])
SIZES = dict(n_solids=8, n_planes=2, n_proxies=4)  # one compiled renderer for these tests
LIGHTS = rc.Lights(
    np.array([[0.0, 0.0, 3.0]]), np.array([[1.0, 1.0, 1.0]]), np.array([3.0]), np.zeros(3)
)


def flat(color=(0.5, 0.5, 0.5)):
    return {"color": color}


def scene_of(*solids, proxies=None):
    return rc.prepare(pr.concat(solids), LIGHTS, proxies, **SIZES)


def test_ellipsoid_silhouette_is_its_projected_ellipse(rng):
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    R *= np.sign(np.linalg.det(R))
    axes = np.array([0.3, 0.18, 0.1])
    center = np.array([0.05, -0.03, 0.0])
    scene = scene_of(pr.ellipsoid(center, axes, R, **flat()).with_obj(0))
    Rc, tc = look_at([0.3, -1.1, 0.5], [0.0, 0.0, 0.0])
    out = rc.render(scene, K_SMALL, Rc, tc, width=W, height=H, K=4)
    mask = np.asarray(out["instance"]) == 0
    P = K_SMALL @ np.concatenate([Rc, tc[:, None]], axis=1)
    e, ok = project_ellipsoid(Ellipsoid(center[None], axes[None], R[None]), P[None])
    assert bool(ok[0])
    C = np.asarray(ellipse_to_conic(e))[0]
    u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    x = np.stack([u, v, np.ones_like(u)], -1)
    q = np.einsum("hwi,ij,hwj->hw", x, C, x)
    inside = q < 0
    # Disagreements only at pixels whose centre is within a pixel of the boundary.
    g = np.linalg.norm(np.stack(np.gradient(q), -1), axis=-1)
    near = np.abs(q) < 1.0 * g
    assert np.all((mask == inside) | near)
    assert mask.sum() > 250
    # Depth: camera z of the first intersection of each pixel's ray, solved here directly.
    Kinv = np.linalg.inv(K_SMALL)
    d = np.einsum("ij,hwj->hwi", Rc.T @ Kinv, x)  # world ray per unit camera depth
    o = -Rc.T @ tc
    Sinv = R @ np.diag(axes**-2) @ R.T
    oc = o - center
    a = np.einsum("hwi,ij,hwj->hw", d, Sinv, d)
    b = np.einsum("hwi,ij,j->hw", d, Sinv, oc)
    c = oc @ Sinv @ oc - 1
    disc = b * b - a * c
    z = (-b - np.sqrt(np.where(disc > 0, disc, 0))) / a
    depth = np.asarray(out["depth"])
    np.testing.assert_allclose(depth[mask & ~near], z[mask & ~near], atol=2e-5)
    assert np.all(depth[~mask] == 0)


def test_box_cylinder_and_floor_depths():
    floor = pr.half_space([0, 0, 0], [0, 0, 1], **flat())
    box = pr.box([0.3, 0.0, 0.1], [0.1, 0.15, 0.1], **flat()).with_obj(0)
    cyl = pr.cylinder([-0.3, 0.0, 0.15], 0.1, 0.15, **flat()).with_obj(1)
    scene = scene_of(box, cyl, floor)
    # Looking straight down from 2 m: box top (z = 0.2) at depth 1.8, cylinder top at 1.7.
    Rc = np.diag([1.0, -1.0, -1.0])
    tc = -Rc @ np.array([0.0, 0.0, 2.0])
    out = rc.render(scene, K_SMALL, Rc, tc, width=W, height=H, K=4)
    inst, depth = np.asarray(out["instance"]), np.asarray(out["depth"])
    u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    # World (x, y) where each pixel's ray crosses height z (camera depth 2 − z).
    at = lambda z: ((u - 31.5) * (2 - z) / 60.0, -(v - 23.5) * (2 - z) / 60.0)
    x, y = at(0.2)
    top = (np.abs(x - 0.3) < 0.1 - 1e-3) & (np.abs(y) < 0.15 - 1e-3)
    x, y = at(0.3)
    disc = np.hypot(x + 0.3, y) < 0.1 - 1e-3
    assert top.sum() > 40 and disc.sum() > 20
    assert np.all(inst[top] == 0) and np.all(inst[disc] == 1)
    np.testing.assert_allclose(depth[top], 1.8, atol=1e-5)
    np.testing.assert_allclose(depth[disc], 1.7, atol=1e-5)
    np.testing.assert_allclose(depth[inst == -1], 2.0, atol=1e-5)  # the floor
    # Side faces seen in perspective lie between the tops and the floor.
    assert np.all((depth[inst >= 0] > 1.7 - 1e-5) & (depth[inst >= 0] < 2.0))
    # The box's pixel extent: bottom edge x = 0.2 at depth 2, top edge x = 0.4 at depth 1.8.
    xs = np.nonzero(inst == 0)[1]
    assert (xs.min(), xs.max()) == (38, 44)


def test_occluded_instances_stay_in_the_hit_mask_and_K_does_not_matter():
    near = pr.ellipsoid([0, 0, 0.5], [0.2, 0.2, 0.2], **flat()).with_obj(0)
    far = pr.ellipsoid([0, 0, -0.5], [0.3, 0.3, 0.3], **flat()).with_obj(1)
    side = pr.box([0.45, 0.0, 0.0], [0.05, 0.3, 0.3], **flat()).with_obj(2)
    scene = scene_of(near, far, side)
    Rc, tc = look_at([0.0, 0.3, 2.5], [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.0))
    kw = dict(width=W, height=H, tile=16)
    full = rc.render(scene, K_SMALL, Rc, tc, K=4, **kw)
    two = rc.render(scene, K_SMALL, Rc, tc, K=2, **kw)
    exact = rc.render_exact(scene, K_SMALL, Rc, tc, K=2, **kw)
    assert int(full["overflow"]) == 0 and int(two["overflow"]) > 0
    for key in ("rgb", "depth", "instance", "hits"):
        np.testing.assert_array_equal(np.asarray(exact[key]), np.asarray(full[key]))
    inst, hits = np.asarray(full["instance"]), np.asarray(full["hits"])
    behind = (inst == 0) & ((hits >> 1) & 1 > 0)
    assert behind.sum() > 50  # the far sphere is hidden there, yet its full mask covers it
    assert np.all((hits[inst >= 0] >> inst[inst >= 0]) & 1 == 1)


def test_supersampling_keeps_labels_and_smooths_colour(rng):
    scene = scene_of(
        pr.ellipsoid([0, 0, 0], [0.3, 0.2, 0.2], texture="stripes", tex_freq=6.0,
                     color=[0.9, 0.2, 0.2], color2=[0.1, 0.1, 0.8]).with_obj(0),
        pr.half_space([0, 0, -0.2], [0, 0, 1], **flat()),
    )  # fmt: skip
    Rc, tc = look_at([0.3, -1.5, 0.8], [0.0, 0.0, 0.0])
    one = rc.render(scene, K_SMALL, Rc, tc, width=W, height=H, K=4)
    two = rc.render(scene, K_SMALL, Rc, tc, width=W, height=H, K=4, supersample=2)
    for key in ("depth", "instance", "hits"):
        np.testing.assert_array_equal(np.asarray(one[key]), np.asarray(two[key]))
    a, b = np.asarray(one["rgb"]), np.asarray(two["rgb"])
    assert a.shape == b.shape == (H, W, 3)
    # Averaging 4 samples lowers the pixel-to-pixel variation across the stripes.
    assert np.abs(np.diff(b, axis=1)).mean() < np.abs(np.diff(a, axis=1)).mean()


def test_shadow_darkens_the_floor_below_an_object():
    ball = pr.ellipsoid([0, 0, 0.3], [0.15, 0.15, 0.15], **flat()).with_obj(0)
    floor = pr.half_space([0, 0, 0], [0, 0, 1], **flat())
    proxy = Ellipsoid(np.array([[0, 0, 0.3]]), np.full((1, 3), 0.15), np.eye(3)[None])
    scene = scene_of(ball, floor, proxies=proxy)
    Rc, tc = look_at([1.2, -1.2, 1.5], [0.0, 0.0, 0.0])
    out = rc.render(scene, K_SMALL, Rc, tc, width=W, height=H, K=4)
    P = K_SMALL @ np.concatenate([Rc, tc[:, None]], axis=1)
    x = P @ np.array([0.0, 0.0, 0.0, 1.0])  # the floor point right below the ball (light above)
    u, v = np.round(x[:2] / x[2]).astype(int)
    rgb, inst = np.asarray(out["rgb"]), np.asarray(out["instance"])
    assert inst[v, u] == -1
    lit = rgb[inst == -1].max()
    assert rgb[v, u].max() < 0.3 * lit


def test_library_objects_are_linemod_sized_and_not_ellipsoids(rng):
    lib = ob.library(ob.LINEMOD_NAMES)
    assert len(lib) >= 12
    ious = {}
    for name, m in lib.items():
        assert 2 <= len(m.solids) <= 6, name
        assert 0.08 <= m.bbox_size.max() <= 0.30, (name, m.bbox_size)
        np.testing.assert_allclose(m.bbox_min + m.bbox_size / 2, 0.0, atol=1e-9)  # BOP origin
        assert np.all(np.abs(np.linalg.norm(m.normals, axis=1) - 1) < 1e-6)
        # Views as in the linemod preset; the inscribed ellipse of the object's box against
        # the projection of its moment ellipsoid (the solid one: semi-axes √5 σ).
        P = m.points
        c = P.mean(0)
        w, V = np.linalg.eigh(np.cov((P - c).T))
        q = Ellipsoid(c[None], np.sqrt(5 * w)[None], (V * np.sign(np.linalg.det(V)))[None])
        vals = []
        for _ in range(8):
            layout = type("L", (), {"instances": ()})()
            Rc, tc = scenes.camera_linemod(rng, layout)
            Pm = scenes.LINEMOD_K @ np.concatenate([Rc, tc[:, None]], axis=1)
            e, ok = project_ellipsoid(q, Pm[None])
            x = (P @ Rc.T + tc) @ scenes.LINEMOD_K.T
            uv = x[:, :2] / x[:, 2:]
            box = np.concatenate([uv.min(0) - 0.5, uv.max(0) + 0.5])
            vals.append(float(ellipse_iou(ellipse_from_box(box[None]), e)[0]))
        ious[name] = np.mean(vals)
    print("IoU(inscribed ellipse of the box, projected moment ellipsoid), mean of 8 views:")
    print("  " + ", ".join(f"{k} {v:.2f}" for k, v in ious.items()))
    assert np.mean(list(ious.values())) < 0.85 and max(ious.values()) < 0.92


def test_room_layout_has_repeated_categories(rng):
    layout = scenes.layout_room(rng)
    names = [i.name for i in layout.instances]
    assert 8 <= len(names) <= 12 and names.count("chair") == 3
    assert len(layout.solids) <= scenes.PRESETS["room"]["n_solids"] + 6
    dists = []
    for i in range(12):
        R, t = scenes.camera_room(rng, layout, 10 * i)
        C = -R.T @ t
        dists += [np.linalg.norm(C - inst.t) for inst in layout.instances]
    assert 2.0 <= np.median(dists) <= 6.0


def test_cli_writes_a_bop_dataset_deterministically_and_resumes(tmp_path, capsys):
    args = ["--preset", "linemod", "--objects", "driller", "9", "--scale", "0.1", "--quiet"]
    out = tmp_path / "a"
    assert synth_main([*args, "--out", str(out), "--images", "2"]) == 0
    ds = BopDataset(out, "test")
    assert len(ds) == 4 and ds.scene_ids == [8, 9]
    info = models_info(out)
    assert sorted(info) == list(range(1, 16))
    assert info[8].diameter == pytest.approx(ob.library(["driller"])["driller"].diameter, rel=1e-6)
    f = ds[0]
    assert (f.width, f.height) == (64, 48) and f.image().shape == (48, 64, 3)
    target = f.object(8)
    np.testing.assert_allclose(f.R_w2c, target.R, atol=1e-6)  # world = target's model frame
    # The target's model points, projected with the GT pose, land in its full mask, and their
    # camera depths agree with the depth image where it is visible.
    pts = model_points(out, 8)
    x = (pts @ target.R.T + target.t) @ f.K.T
    uv = np.round(x[:, :2] / x[:, 2:]).astype(int)
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < 64) & (uv[:, 1] >= 0) & (uv[:, 1] < 48)
    import cv2

    mask = cv2.imread(str(target.mask_path), cv2.IMREAD_GRAYSCALE) > 0
    mask = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    assert mask[uv[ok, 1], uv[ok, 0]].mean() > 0.97
    assert target.visib_fract > 0.3 and target.bbox_visib is not None
    depth = f.depth()
    vis = cv2.imread(str(target.mask_visib_path), cv2.IMREAD_GRAYSCALE) > 0
    assert np.all(depth[vis] > 0)
    assert 0.4 < np.median(depth[vis]) < 1.4
    # Deterministic: a second run writes the same bytes; resumable: more images only add.
    again = tmp_path / "b"
    synth_main([*args[:2], "--objects", "duck", *args[5:], "--out", str(again), "--images", "2"])
    for p in (out / "test" / "000009").rglob("*"):
        if p.is_file():
            assert p.read_bytes() == (again / p.relative_to(out)).read_bytes(), p
    first = (out / "test" / "000008" / "rgb" / "000000.png").stat().st_mtime_ns
    synth_main([*args, "--out", str(out), "--images", "3"])
    assert (out / "test" / "000008" / "rgb" / "000000.png").stat().st_mtime_ns == first
    assert len(BopDataset(out, "test")) == 6
    gt = json.loads((out / "test" / "000008" / "scene_gt.json").read_text())
    assert sorted(gt, key=int) == ["0", "1", "2"]
