"""Train a MoCha head: ``python train_dtu.py --config configs/mvs/dtu.yaml [key=value ...]``.

A thin wrapper: exactly ``mocha train ...``.
"""

import sys

from mocha_mvs.cli import main

if __name__ == "__main__":
    sys.exit(main(["train", *sys.argv[1:]]))
