"""``python -m ionspark``: the command line."""

import sys

from ionspark.cli import main

sys.exit(main())
