"""The client SDK runs without the server's dependencies (what `pip install .[client]` gives)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

SCRIPT = """
import sys
BLOCKED = {"server", "fastapi", "starlette", "sqlalchemy", "alembic", "pycolmap", "uvicorn", "onnx"}

class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ModuleNotFoundError(f"blocked: {name}")
        return None

sys.meta_path.insert(0, Block())
import numpy as np
from client import Localizer
with Localizer.from_checkpoint(sys.argv[1]) as loc:
    r = loc.localize(np.zeros((240, 320, 3), np.uint8))
print(r.backend, sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED))
"""


def test_client_imports_and_localizes_without_server_packages(checkpoints):
    out = subprocess.run([sys.executable, "-c", SCRIPT, str(checkpoints[0])], cwd=REPO, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["onnx", "[]"]
