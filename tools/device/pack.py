"""Pack the checkpoints of a folder into tars under the size a returned device file may have.

    python tools/device/pack.py <folder> <out dir> <prefix> [--max-mib 15]

writes <prefix>_a.tar, <prefix>_b.tar, ... into <out dir>, each holding whole ``*.pt`` files and
at most ``--max-mib`` MiB (a file larger than that gets a tar of its own, and a warning).
"""

from __future__ import annotations

import argparse
import string
import sys
import tarfile
from pathlib import Path


def groups(files: list[Path], limit: int) -> list[list[Path]]:
    """Consecutive files, greedily, into groups of at most ``limit`` bytes each."""
    out: list[list[Path]] = []
    size = 0
    for f in files:
        n = f.stat().st_size
        if not out or size + n > limit:
            out.append([])
            size = 0
        out[-1].append(f)
        size += n
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("src", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("prefix")
    ap.add_argument("--max-mib", type=float, default=15.0)
    args = ap.parse_args(argv)
    limit = int(args.max_mib * 2**20)
    files = sorted(args.src.glob("*.pt"))
    if not files:
        print(f"== pack: no *.pt in {args.src}")
        return 0
    parts = groups(files, limit)
    if len(parts) > len(string.ascii_lowercase):
        sys.exit(f"pack: {len(parts)} tars needed, at most {len(string.ascii_lowercase)}")
    for letter, part in zip(string.ascii_lowercase, parts):
        name = args.out / f"{args.prefix}_{letter}.tar"
        with tarfile.open(name, "w") as tar:
            for f in part:
                tar.add(f, arcname=f.name)
        big = " (over the limit on its own)" if sum(f.stat().st_size for f in part) > limit else ""
        print(f"== {name.name}: {' '.join(f.name for f in part)}{big}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
