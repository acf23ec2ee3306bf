"""All-or-nothing output of ``lsw eval``: files are written into a hidden folder inside the run folder
and moved into place only by :meth:`Staging.commit`; :meth:`Staging.discard` (on an error or Ctrl-C)
removes them, so an interrupted evaluation leaves the run folder as it was.

    with Staging(run_dir) as stage:          # discard() on any exception, KeyboardInterrupt included
        write_mesh(stage.path("mesh.ply"), ...)
        stage.commit(metrics={"eval": ev})   # os.replace of every staged file, then metrics.json merge
"""
from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path


class Staging:
    def __init__(self, run_dir):
        self.run_dir = Path(run_dir)
        self.dir = Path(tempfile.mkdtemp(prefix=".lsw-eval-", dir=self.run_dir))
        self.committed = False

    def path(self, name: str) -> Path:
        """Where to write the file that will become RUN_DIR/name (a plain file name)."""
        if Path(name).name != name:
            raise ValueError(f"Staging.path: expected a plain file name, got {name!r}")
        return self.dir / name

    def commit(self, metrics: dict | None = None) -> list:
        """Move every staged file into the run folder (replacing older ones), merge ``metrics`` into
        RUN_DIR/metrics.json; returns the names moved."""
        from lsw.eval.report import update_metrics
        names = sorted(p.name for p in self.dir.iterdir() if p.is_file())
        for name in names:
            os.replace(self.dir / name, self.run_dir / name)
        if metrics:
            update_metrics(self.run_dir, metrics)
        self.committed = True
        self.discard()
        return names

    def discard(self) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)

    def __enter__(self) -> "Staging":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.discard()
