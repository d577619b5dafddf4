"""Bad arguments to jaxell's CLIs: each exits with status 2 and a message naming the flag or
the file, before doing any work (nothing is written), instead of exiting 0 with an unusable
result (``--images 0`` wrote no split, ``--scale 0`` wrote fx = 0) or a traceback."""
# ruff: noqa: E501  (one case per line: the tables read as tables)

import re

import pytest

from jaxell.data.colmap import main as colmap_main
from jaxell.data.scene import main as scene_main
from jaxell.data.synth.__main__ import main as synth_main
from jaxell.nn.train import main as train_main

CASES = [
    # (CLI, argv after the output flag, message on stderr)
    (synth_main, ["--preset", "linemod", "--images", "0"], r"--images: must be an integer >= 1, got 0"),
    (synth_main, ["--preset", "linemod", "--images", "-1"], r"--images: must be an integer >= 1, got -1"),
    (synth_main, ["--preset", "linemod", "--scale", "0"], r"--scale: must be in \[0\.05, 8\]"),
    (synth_main, ["--preset", "linemod", "--scale", "-1"], r"--scale: must be in \[0\.05, 8\]"),
    (synth_main, ["--preset", "linemod", "--scale", "nan"], r"--scale: must be in \[0\.05, 8\]"),
    (synth_main, ["--preset", "room", "--scenes", "-2"], r"--scenes: must be an integer >= 1, got -2"),
    (synth_main, ["--preset", "linemod", "--scenes", "3"], r"--scenes is for the room preset"),
    (synth_main, ["--preset", "linemod", "--objects", "teapot"], r"unknown object 'teapot'"),
    (synth_main, ["--preset", "linemod", "--split", "../x"], r"--split must be a folder name"),
    (scene_main, ["annotate", "--scene", "s.json", "--cameras", ".", "--min-inside", "1.5"], r"--min-inside: must be in \[0, 1\], got 1\.5"),
    (scene_main, ["build", "--cameras", ".", "--boxes", "b.json", "--min-iou", "-0.1"], r"--min-iou: must be in \[0, 1\]"),
    (scene_main, ["build", "--cameras", "nothere", "--boxes", "b.json"], r"build: error: nothere: cameras folder not found"),
    (train_main, ["--toy", "0"], r"--toy must be >= 1, got 0"),
    (train_main, ["--toy", "16", "--epochs", "0"], r"--epochs must be >= 1, got 0"),
    (train_main, ["--toy", "16", "--lr=-1e-3"], r"--lr must be a positive number, got -0\.001"),
    (train_main, ["--toy", "16", "--width", "0"], r"--width must be a positive number, got 0\.0"),
    (train_main, ["--toy", "16", "--input-size", "4"], r"input_size must be an integer >= 8, got 4"),
    (train_main, ["--toy", "16", "--seed=-3"], r"seed must be an integer >= 0, got -3"),
    (train_main, ["--data", "nothere.npz"], r"--data: file not found: nothere\.npz"),
    (colmap_main, ["undistort", "--model", "m", "--images", "i", "--max-image-size", "0"], r"--max-image-size must be -1 or positive, got 0"),
    (colmap_main, ["undistort", "--model", "nothere", "--images", "i"], r"nothere: COLMAP model folder not found"),
]  # fmt: skip


@pytest.mark.parametrize("cli, argv, message", CASES, ids=lambda x: getattr(x, "__module__", None))
def test_cli_refuses(tmp_path, monkeypatch, capsys, cli, argv, message):
    monkeypatch.chdir(tmp_path)
    out = {synth_main: ["--out", "ds"], train_main: ["--out", "run"], colmap_main: ["--out", "ws"]}
    if cli is scene_main:
        argv = argv + ["--out", "o.json"]
    else:
        argv = argv + out[cli]
    with pytest.raises(SystemExit) as e:
        cli(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert re.search(message, err), err
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # nothing written
