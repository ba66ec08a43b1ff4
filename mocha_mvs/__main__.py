"""``python -m mocha_mvs`` is ``mocha``."""

import sys

from mocha_mvs.cli import main

if __name__ == "__main__":
    sys.exit(main())
