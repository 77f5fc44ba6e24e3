"""The output-folder lock (``_io.lock_dir``): a refused run leaves no empty folder behind, results stay."""

from __future__ import annotations

from pathlib import Path

import pytest

from jaxdsc._io import LOCK_FILE, lock_dir


def test_a_refused_run_leaves_no_folder(tmp_path: Path) -> None:
    new = tmp_path / "new" / "run"
    with pytest.raises(RuntimeError), lock_dir(new):
        raise RuntimeError("refused before writing")
    assert not new.exists() and (tmp_path / "new").exists()  # only the folder it created, not its parents
    with pytest.raises(KeyboardInterrupt), lock_dir(new):
        (new / "checkpoint.npz").write_text("x")  # something written: the folder stays
        raise KeyboardInterrupt
    assert sorted(p.name for p in new.iterdir()) == sorted([LOCK_FILE, "checkpoint.npz"])
    old = tmp_path / "old"
    old.mkdir()
    with pytest.raises(RuntimeError), lock_dir(old):
        raise RuntimeError
    assert old.exists()  # a folder that was there before stays
    ok = tmp_path / "ok"
    with lock_dir(ok):
        pass
    assert ok.exists()  # a run that ends normally keeps its folder
