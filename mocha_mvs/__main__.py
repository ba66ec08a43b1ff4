"""``python -m mocha_mvs`` is ``mocha``."""

import sys

from mocha_mvs.cli import main

sys.exit(main())
