"""The output-folder lock (``_io.lock_dir``): a refused run leaves no empty folder behind, results stay; an atomic
write that a Ctrl-C interrupts still lands whole."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import numpy as np
import pytest

from jaxdsc._io import LOCK_FILE, atomic_savez, lock_dir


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


def test_sigint_during_an_atomic_write_is_raised_after_the_file_lands(tmp_path: Path, monkeypatch) -> None:
    """A SIGINT inside ``np.savez``'s zip stream used to surface as numpy's ``ValueError: Can't close the ZIP
    file ...`` (the CLI then exited 2, not 130): the write finishes, then the ``KeyboardInterrupt`` comes."""
    # Python's own Ctrl-C handler, as an interactive run has it (a process started in the background
    # inherits SIGINT ignored, and then Python installs none)
    inherited = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        real = np.savez

        def savez_hit_by_ctrl_c(f, **arrays):  # the signal arrives in the middle of the zip stream
            os.kill(os.getpid(), signal.SIGINT)
            real(f, **arrays)

        monkeypatch.setattr(np, "savez", savez_hit_by_ctrl_c)
        path = tmp_path / "checkpoint.npz"
        with pytest.raises(KeyboardInterrupt) as e:
            atomic_savez(path, {"a": np.arange(1000)})
        assert e.value.__context__ is None  # a plain interrupt, not one hidden in a library's error
        with np.load(path) as z:
            assert (z["a"] == np.arange(1000)).all()
        assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.npz"]  # no temporary left
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the handler is back
    finally:  # (None: a handler not installed from Python, which cannot be put back; the default then)
        signal.signal(signal.SIGINT, signal.SIG_DFL if inherited is None else inherited)
