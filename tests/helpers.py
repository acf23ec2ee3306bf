"""Helpers shared by several test modules (imported as ``from helpers import ...``; pytest puts tests/ on
sys.path)."""
from __future__ import annotations


def tiny_capacity_at_begin(monkeypatch):
    """Every StepHarness.begin sets a far too small fixed capacity (16 intersections): the next renders
    overflow; the capacity the harness raises after the overflow is kept until the next begin."""
    from lsw.slam.harness import StepHarness
    begin = StepHarness.begin

    def tiny_begin(self, count=0, key=None):
        begin(self, count, key)
        if self.fixed is not None:
            self.fixed.set_capacity(16)
            self.invalidate()

    monkeypatch.setattr(StepHarness, "begin", tiny_begin)
