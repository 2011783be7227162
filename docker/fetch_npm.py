"""Fetch the browser console's npm packages into node_modules inside the image, without node.

Reads frontend/package-lock.json, downloads each locked package's tarball from the npm registry,
checks it against the lock file's sha512 integrity, and unpacks it. The image build needs this
because neither base image (python:3.12-slim, or the Debian stand-in) has node or npm; the
result is what `npm ci` would install for a lock file of plain packages without scripts.

Usage: python3 fetch_npm.py LOCKFILE DEST [REGISTRY]
"""

from __future__ import annotations

import base64
import hashlib
import io
import json
import sys
import tarfile
import urllib.request
from pathlib import Path

REGISTRY = "https://registry.npmjs.org"
# The "data" extraction filter where this Python has it (3.11.4+ and Debian's backports).
SAFE: dict[str, str] = {"filter": "data"} if hasattr(tarfile, "data_filter") else {}


def fetch(lockfile: Path, dest: Path, registry: str = REGISTRY) -> list[str]:
    lock = json.loads(lockfile.read_text(encoding="utf-8"))
    installed = []
    for key, info in lock.get("packages", {}).items():
        if not key.startswith("node_modules/"):
            continue
        name = key.removeprefix("node_modules/")
        version = info["version"]
        algorithm, _, digest = info["integrity"].partition("-")
        if algorithm != "sha512":
            raise SystemExit(f"fetch_npm: {name}: unsupported integrity {algorithm}")
        url = info.get("resolved") or (
            f"{registry.rstrip('/')}/{name}/-/{name.rsplit('/', 1)[-1]}-{version}.tgz"
        )
        with urllib.request.urlopen(url, timeout=60) as response:
            data = response.read()
        if base64.b64encode(hashlib.sha512(data).digest()).decode() != digest:
            raise SystemExit(f"fetch_npm: {name} {version}: the tarball does not match the lock")
        target = dest / name
        target.mkdir(parents=True, exist_ok=True)
        with tarfile.open(fileobj=io.BytesIO(data), mode="r:gz") as tar:
            for member in tar.getmembers():
                # npm tarballs put everything under package/; keep only regular files and dirs.
                parts = Path(member.name).parts
                if len(parts) < 2 or ".." in parts or not (member.isfile() or member.isdir()):
                    continue
                member.name = str(Path(*parts[1:]))
                tar.extract(member, target, **SAFE)
        installed.append(f"{name}@{version}")
    return installed


if __name__ == "__main__":
    if len(sys.argv) not in (3, 4):
        raise SystemExit("usage: fetch_npm.py LOCKFILE DEST [REGISTRY]")
    done = fetch(Path(sys.argv[1]), Path(sys.argv[2]), *sys.argv[3:])
    print("fetch_npm: installed " + ", ".join(done))
