"""Foxglove's own TypeScript readers and WebSocket client, run with Node.js from tests/foxglove/.

:func:`install` copies the scripts and ``npm ci``-installs their pinned packages into a
folder (the ``foxglove_js`` fixture of tests/conftest.py does it once per session);
:func:`foxglove_decode` decodes MCAP files with them, :func:`start_client` and
:func:`client_result` subscribe to a live Foxglove WebSocket server.
"""
from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

__all__ = ["missing_tools", "install", "foxglove_decode", "start_client", "client_result"]

JS_SRC = Path(__file__).resolve().parents[1] / "foxglove"


def missing_tools() -> str | None:
    """Why the scripts cannot run here (no ``node`` or ``npm`` on PATH), or None."""
    if shutil.which("node") and shutil.which("npm"):
        return None
    return ("Node.js (`node` and `npm`) is not installed: Foxglove's TypeScript readers "
            "cannot run here")


def install(d: Path) -> dict:
    """Copy the scripts into `d` and ``npm ci`` their packages; ``{"dir", "node"}``."""
    node, npm = shutil.which("node"), shutil.which("npm")
    for f in JS_SRC.iterdir():
        if f.is_file():
            shutil.copy(f, d / f.name)
    r = subprocess.run([npm, "ci", "--no-audit", "--no-fund", "--prefer-offline"], cwd=d,
                       capture_output=True, text=True, timeout=300)
    if r.returncode != 0:
        raise AssertionError(f"npm ci failed in {d}:\n{r.stdout}\n{r.stderr}")
    return {"dir": d, "node": node}


def foxglove_decode(js, paths) -> list[dict]:
    """Each file of `paths` as Foxglove's readers decode it (checks, records, messages)."""
    r = subprocess.run([js["node"], str(js["dir"] / "decode_mcap.mjs"), *map(str, paths)],
                       capture_output=True, text=True, timeout=120)
    try:
        out = json.loads(r.stdout)
    except json.JSONDecodeError:
        raise AssertionError(f"decode_mcap.mjs printed no JSON (rc {r.returncode}):\n"
                             f"{r.stdout[-2000:]}\n{r.stderr[-4000:]}") from None
    errors = [f"{x['file']}: {x['error']}" for x in out if "error" in x]
    assert not errors, "\n".join(errors)
    assert r.returncode == 0, r.stderr
    return out


def start_client(js, url, count, topics, timeout_ms=20_000):
    """Foxglove's WebSocket client on `url`, taking `count` messages of each of `topics`."""
    return subprocess.Popen([js["node"], str(js["dir"] / "live_client.mjs"), url, str(count),
                             str(timeout_ms), *topics],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def client_result(p, timeout_s=30.0) -> dict:
    """What a :func:`start_client` process received (fails on its error or exit status)."""
    out, err = p.communicate(timeout=timeout_s)
    try:
        res = json.loads(out)
    except json.JSONDecodeError:
        raise AssertionError(f"live_client.mjs printed no JSON (rc {p.returncode}):\n{err}") \
            from None
    assert "error" not in res and p.returncode == 0, (res.get("error"), err[-2000:])
    return res
