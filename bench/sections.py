"""Each benchmark owns one section of docs/benchmarks.md, between its start and end markers."""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path
from typing import Any


def cpu() -> tuple[str, list[str]]:
    """The CPU model and which of AVX2, AVX-512 and AMX it has: training is deterministic per
    host, and the float kernels it runs differ between these."""
    model, flags = platform.processor() or platform.machine(), set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
            elif line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
                break  # model name comes first in each processor's block
    except OSError:
        pass
    return model, [f for f in ("avx2", "avx512f", "amx_tile") if f in flags]


def host() -> str:
    """The CPU with its vector extensions and the core count, e.g. "AMD EPYC (avx2), 2 cores":
    what every bench names its figures by. Training is deterministic per host, and the hosts differ
    from session to session (AVX2 on one, AVX-512 and AMX on another), so timings are only
    compared on one."""
    model, isa = cpu()
    return f"{model} ({', '.join(isa) or 'no AVX2'}), {os.cpu_count()} cores"


def write_section(doc: Path, start: str, end: str, text: str, heading: str) -> None:
    """Replace the text between the markers, or append the section under `heading`."""
    section = f"{start}\n{text}\n{end}"
    body = (
        doc.read_text()
        if doc.exists()
        else "# Benchmarks\n\nEach benchmark writes its own section.\n"
    )
    if start in body and end in body:
        head, rest = body.split(start, 1)
        body = head + section + rest.split(end, 1)[1]
    else:
        body = body.rstrip("\n") + f"\n\n## {heading}\n\n" + section + "\n"
    doc.write_text(body)


def say(msg: str) -> None:
    """A bench's progress line, stamped with the time of day."""
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


class Kept:
    """The finished steps of a resumable bench, one JSON each under its git-ignored folder."""

    def __init__(self, out: Path) -> None:
        self.out = out

    def load(self, name: str) -> Any:
        path = self.out / f"{name}.json"
        return json.loads(path.read_text()) if path.exists() else None

    def save(self, name: str, value: Any) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / f"{name}.json").write_text(json.dumps(value, indent=1, default=str))
