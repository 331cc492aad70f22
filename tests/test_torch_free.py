"""The core never imports torch: only rangekit.torch (the ``rangekit[torch]`` extra) does."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

CORE_MODULES = ("rangekit", "rangekit.rcd", "rangekit.targets", "rangekit.augment", "rangekit.shards",
                "rangekit.synth", "rangekit.convert", "rangekit.datasets", "rangekit.decode", "rangekit.metrics")


def test_core_modules_leave_torch_unimported():
    script = (
        "import importlib, importlib.util, sys\n"
        f"for name in {CORE_MODULES!r}:\n"
        "    if name == 'rangekit' or importlib.util.find_spec(name) is not None:\n"
        "        importlib.import_module(name)\n"
        "import rangekit.shards as s\n"
        "print('torch' in sys.modules, sorted(m for m in sys.modules if m.startswith('rangekit')))\n"
    )
    result = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, check=True,
                            env={**os.environ, "PYTHONPATH": str(REPO)})
    imported_torch, modules = result.stdout.split(" ", 1)
    assert "rangekit.targets" in modules and "rangekit.synth" in modules
    assert imported_torch == "False", modules
