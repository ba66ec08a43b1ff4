"""Fuse depth maps into a point cloud: ``python fuse.py --scan-dir SCAN --depth-dir DEPTHS --out FILE.ply``.

A thin wrapper: exactly ``mocha fuse ...``.
"""

import sys

from mocha_mvs.cli import main

if __name__ == "__main__":
    sys.exit(main(["fuse", *sys.argv[1:]]))
