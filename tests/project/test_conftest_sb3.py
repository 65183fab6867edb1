"""Without Stable-Baselines3 the doctests of ``wrappers/`` still collect: the root
``conftest.py`` leaves out the SB3 adapter package ``wrappers/sb3/``."""

from __future__ import annotations

import subprocess
import sys

from tests.helpers import ROOT, generous

# A pytest run in which ``stable_baselines3`` is not found, as in an environment without the
# ``[sb3]`` extra: the path finder of ``sys.meta_path`` is replaced by one that finds
# everything else.
COLLECT_WITHOUT_SB3 = """
import importlib.machinery
import importlib.util
import sys


class PathFinderWithoutSB3(importlib.machinery.PathFinder):
    @classmethod
    def find_spec(cls, name, path=None, target=None):
        if name.partition(".")[0] == "stable_baselines3":
            return None
        return super().find_spec(name, path, target)


sys.meta_path[:] = [PathFinderWithoutSB3 if finder is importlib.machinery.PathFinder else finder
                    for finder in sys.meta_path]
import pytest

assert importlib.util.find_spec("stable_baselines3") is None
sys.exit(pytest.main(["--collect-only", "-q", "-p", "no:cacheprovider", "wrappers"]))
"""


def test_wrappers_collect_without_stable_baselines3() -> None:
    proc = subprocess.run([sys.executable, "-c", COLLECT_WITHOUT_SB3], cwd=ROOT,
                          capture_output=True, text=True, timeout=generous(120))
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out
    assert "wrappers/pome_wrapper.py::" in out, out  # the other modules' doctests collected
    assert "wrappers/sb3" not in out, out
