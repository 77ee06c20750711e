"""Trim the service's virtual environment in the image's build stage (docker/Dockerfile).

Run as ``python docker/slim.py /opt/planshift``.  Removes only what the service never loads, and says
what it removed and how much it saved (the build log keeps it; docker/README.md has the breakdown):

1. CasADi ships ~30 solver plugins, their third-party libraries, headers, CMake files and static
   archives (277 MB).  planshift uses one plugin, ``nlpsol`` "ipopt" (the boundary-curve and
   via-point NLPs).  Kept: the Python module, ``_casadi.so`` and the shared libraries that those and
   ``libcasadi_nlpsol_ipopt.so`` need, transitively (resolved with ``ldd`` against the casadi
   directory).  Everything else in the directory is removed.  A plugin is loaded by name at run time,
   so ``docker/check.sh``'s learn job and plan (which solve the NLPs inside the image) prove the kept
   set is enough.
2. Wheels carry a library as ``libX.so``, ``libX.so.N`` and ``libX.so.N.M`` -- three identical copies.
   Identical files in one directory become relative symlinks to one of them.
3. Test suites (``tests`` directories of numpy, scipy, ...), type stubs and ``__pycache__``.
"""
from __future__ import annotations

import hashlib
import os
import re
import shutil
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

KEEP_CASADI_PLUGINS = ("libcasadi_nlpsol_ipopt.so",)


def size_of(p: Path) -> int:
    if p.is_symlink():
        return 0
    if p.is_file():
        return p.stat().st_size
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file() and not f.is_symlink())


def remove(p: Path) -> int:
    n = size_of(p)
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p)
    else:
        p.unlink()
    return n


def needed(lib: Path, libdir: Path) -> set[str]:
    """Names of the libraries in ``libdir`` that ``lib`` loads (transitively, as ldd resolves them)."""
    out = subprocess.run(["ldd", str(lib)], capture_output=True, text=True, check=True).stdout
    names = set()
    for line in out.splitlines():
        m = re.search(r"=>\s+(\S+)", line)
        if m and Path(m.group(1)).resolve().parent == libdir.resolve():
            names.add(Path(m.group(1)).name)
    return names


def slim_casadi(site: Path) -> int:
    d = site / "casadi"
    if not d.is_dir():
        return 0
    roots = ["_casadi.so", *KEEP_CASADI_PLUGINS]
    keep = set(roots)
    for r in roots:
        keep |= needed(d / r, d)
    # a kept name may be a symlink or a copy of another file of the same library: keep what it resolves to
    keep |= {(d / k).resolve().name for k in list(keep)}
    saved = 0
    for p in sorted(d.iterdir()):
        if p.suffix in (".py",) or p.name in keep:
            continue
        saved += remove(p)
    missing = [k for k in keep if not (d / k).exists()]
    if missing:
        sys.exit(f"slim: casadi lost libraries it needs: {missing}")
    return saved


def dedupe(site: Path) -> int:
    saved = 0
    by_dir: dict[Path, dict[tuple[int, str], list[Path]]] = defaultdict(lambda: defaultdict(list))
    for p in site.rglob("*"):
        if p.is_file() and not p.is_symlink() and p.stat().st_size > 64 * 1024:
            h = hashlib.sha256(p.read_bytes()).hexdigest()
            by_dir[p.parent][(p.stat().st_size, h)].append(p)
    for groups in by_dir.values():
        for (size, _), files in groups.items():
            if len(files) < 2:
                continue
            files.sort(key=lambda f: (len(f.name), f.name))  # libX.so.1.2.3 is the target
            target = files[-1]
            for f in files[:-1]:
                f.unlink()
                f.symlink_to(target.name)
                saved += size
    return saved


def prune(site: Path) -> int:
    saved = 0
    for p in sorted(site.rglob("*"), key=lambda q: len(q.parts)):
        if not p.exists() and not p.is_symlink():
            continue  # inside a directory already removed
        if p.is_dir() and p.name in ("tests", "__pycache__") and p.parent.name != "site-packages":
            saved += remove(p)
        elif p.is_file() and p.suffix == ".pyi":
            saved += remove(p)
    return saved


def main(prefix: str) -> None:
    sites = list(Path(prefix).glob("lib/python3*/site-packages"))
    if len(sites) != 1:
        sys.exit(f"slim: expected one site-packages under {prefix}, found {sites}")
    site = sites[0]
    before = size_of(site)
    steps = [("casadi plugins and headers", slim_casadi), ("test suites, stubs, caches", prune),
             ("identical copies -> symlinks", dedupe)]
    for what, fn in steps:
        print(f"slim: {what}: -{fn(site) / 1e6:.1f} MB", flush=True)
    print(f"slim: site-packages {before / 1e6:.0f} MB -> {size_of(site) / 1e6:.0f} MB", flush=True)
    for p in sorted(site.iterdir(), key=size_of, reverse=True)[:12]:
        print(f"slim:   {size_of(p) / 1e6:7.1f} MB  {p.name}")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else os.environ.get("VIRTUAL_ENV", "/opt/planshift"))
