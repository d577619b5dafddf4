"""jaxell.io: atomic writes leave a whole file or the previous one, never a partial one."""

import json
import os

import numpy as np
import pytest

from jaxell.io import write_json_atomic, write_text_atomic


def test_json_roundtrip_permissions_and_no_leftovers(tmp_path):
    path = tmp_path / "sub" / "r.json"
    write_json_atomic(path, {"a": np.float32(1.5), "b": np.arange(3), "c": [np.int64(2)]})
    assert json.loads(path.read_text()) == {"a": 1.5, "b": [0, 1, 2], "c": [2]}
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask
    assert [p.name for p in path.parent.iterdir()] == ["r.json"]


def test_failed_write_keeps_the_previous_file(tmp_path, monkeypatch):
    path = tmp_path / "r.json"
    write_text_atomic(path, "old")
    with pytest.raises(TypeError, match="not JSON serialisable"):
        write_json_atomic(path, {"x": object()})
    assert path.read_text() == "old"

    # Interrupted after the data is written, before the rename (a kill, a full disk).
    def interrupted(src, dst):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", interrupted)
    with pytest.raises(KeyboardInterrupt):
        write_text_atomic(path, "new")
    assert path.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["r.json"]
