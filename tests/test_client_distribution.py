"""The client as users install it without the service: the cogrl-client wheel (client/), which
declares httpx alone and runs where torch, numpy and the service cannot be imported, against a
real API and worker."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from tests.conftest import ROOT, Stack

pytestmark = pytest.mark.e2e

# Run in a fresh interpreter: the wheel's folder first on the path, and every module of the
# service and of torch refused at import, so a stray import fails the program.
PROGRAM = r"""
import importlib.abc, json, sys
REFUSED = {"torch", "numpy", "app", "worker", "sim", "learn", "onnxruntime"}

class Refuse(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in REFUSED:
            raise ImportError(f"the client imported {name}")
        return None

sys.meta_path.insert(0, Refuse())
sys.path.insert(0, sys.argv[1])
from cogrl import Client, NotFound

with Client(sys.argv[2], timeout=30.0) as api:
    job = api.submit(preset="formation-5", env_steps=300, restarts=1, eval_episodes=3,
                     hyperparameters=json.loads(sys.argv[3]))
    done = api.wait(job["id"], timeout=240, poll_s=0.5)
    try:
        api.get_job("no-such-job")
        missing = None
    except NotFound as exc:
        missing = exc.problem["status"]
print(json.dumps({"file": __import__("cogrl").__file__, "status": done["status"],
                  "missing": missing, "loaded": sorted(m.split(".")[0] for m in sys.modules)}))
"""


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    # Built from a copy: setuptools leaves build/ and egg-info beside the sources it builds.
    source = shutil.copytree(ROOT / "client", out / "client")
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation"]
        + ["-w", str(out), str(source)],
        check=True,
    )
    [built] = out.glob("cogrl_client-*.whl")
    return built


def test_the_wheel_declares_httpx_alone(wheel: Path) -> None:
    with zipfile.ZipFile(wheel) as z:
        names = z.namelist()
        [meta] = [n for n in names if n.endswith(".dist-info/METADATA")]
        requires = [
            line.split(":", 1)[1].strip()
            for line in z.read(meta).decode().splitlines()
            if line.startswith("Requires-Dist:")
        ]
    assert requires == ["httpx<1,>=0.28"] or requires == ["httpx>=0.28,<1"], requires
    assert {n.split("/")[0] for n in names} == {"cogrl", meta.split("/")[0]}


def test_the_installed_wheel_drives_a_job_without_torch_or_the_service(
    wheel: Path, stack: Stack, tmp_path: Path
) -> None:
    target = tmp_path / "site"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "--quiet",
            "--no-deps",
            "--target",
            str(target),
            str(wheel),
        ],
        check=True,
    )
    from tests.conftest import TINY_HP

    out = subprocess.run(
        [sys.executable, "-I", "-c", PROGRAM, str(target), stack.url, json.dumps(TINY_HP)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    seen = json.loads(out.stdout.strip().splitlines()[-1])
    assert seen["file"].startswith(str(target)), seen["file"]
    assert seen["status"] == "succeeded" and seen["missing"] == 404
    assert not {"torch", "numpy", "app", "worker"} & set(seen["loaded"])
