"""Atomic writes: all or nothing, and the mode any normally created file gets."""
import os
import stat

import pytest

from core.atomic import atomic_path, write_json


@pytest.mark.parametrize("umask", [0o022, 0o027])
def test_written_files_get_the_umasks_mode(tmp_path, umask):
    old = os.umask(umask)
    try:
        write_json(tmp_path / "report.json", {"a": 1})
        (tmp_path / "plain.txt").write_text("x")
    finally:
        os.umask(old)
    mode = stat.S_IMODE((tmp_path / "report.json").stat().st_mode)
    assert mode == 0o666 & ~umask == stat.S_IMODE((tmp_path / "plain.txt").stat().st_mode)


def test_a_failed_write_leaves_the_previous_file(tmp_path):
    target = tmp_path / "points.ply"
    target.write_text("previous")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("cancelled")
    assert target.read_text() == "previous"
    assert [p.name for p in tmp_path.iterdir()] == ["points.ply"]
