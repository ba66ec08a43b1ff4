"""Pack and unpack the zoo scans that travel to the GPU machine (tools/prepare_device_carry.sh zoo,
tools/train_zoo_gpu.sh).

    python3 tools/pack_scans.py ROOT ARCHIVE.tar.xz      pack what the zoo configs read under ROOT
    python3 tools/pack_scans.py --unpack ARCHIVE DIR     unpack into DIR

``ROOT`` holds ``synth_mvs/`` and ``synth_stereo/`` (two ``mocha synth --train-only`` roots). Only the
files that ``configs/zoo/*.yaml`` read are packed: the MVS training layout's ``Cameras/*.txt``,
``Rectified/`` images and ``Depths_raw/`` depth maps and masks, and the stereo pairs' ``im0.png``,
``im1.png`` and ``disp0GT.pfm``; the rest (the 1/4-size depth maps, the right disparities, the
stereo root's own MVS layout) would only take room. xz, because the PFM depth maps compress and the
archive must fit beside the checkout in one call's 64 MiB.
"""

from __future__ import annotations

import argparse
import sys
import tarfile
from pathlib import Path, PurePath

STEREO_FILES = ("im0.png", "im1.png", "disp0GT.pfm")


def wanted(rel: PurePath) -> bool:
    """Whether ``rel`` (relative to ROOT) is read by the zoo configs."""
    if len(rel.parts) < 3:
        return False
    top, sub = rel.parts[0], rel.parts[1]
    if top == "synth_mvs":
        return sub in ("Rectified", "Depths_raw") or (sub == "Cameras" and len(rel.parts) == 3)
    return top == "synth_stereo" and sub == "stereo" and rel.name in STEREO_FILES


def pack(root: Path, archive: Path) -> int:
    files = [p for p in sorted(root.rglob("*")) if p.is_file() and wanted(p.relative_to(root))]
    if not files:
        raise SystemExit(f"pack_scans: nothing to pack under {root} (expected synth_mvs/ and synth_stereo/)")
    tmp = archive.with_name(archive.name + ".tmp")
    with tarfile.open(tmp, "w:xz") as tar:
        for p in files:
            tar.add(p, arcname=str(p.relative_to(root)))
    tmp.replace(archive)  # a stopped run leaves no truncated archive under the final name
    return len(files)


def unpack(archive: Path, folder: Path) -> None:
    with tarfile.open(archive, "r:xz") as tar:
        tar.extractall(folder, filter="data")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("src", type=Path, help="ROOT to pack, or the archive with --unpack")
    p.add_argument("dst", type=Path, help="the archive to write, or the folder to unpack into")
    p.add_argument("--unpack", action="store_true")
    a = p.parse_args()
    if a.unpack:
        if not a.src.is_file():
            raise SystemExit(f"pack_scans: {a.src} not found (run tools/prepare_device_carry.sh zoo)")
        unpack(a.src, a.dst)
        print(f"unpacked {a.src} into {a.dst}")
    else:
        print(f"{a.dst}: {pack(a.src, a.dst)} files")
    return 0


if __name__ == "__main__":
    sys.exit(main())
