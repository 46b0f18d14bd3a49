"""``python -m po4ao.cli``: the command line, as ``po4ao``."""

import sys

from po4ao.cli import main

sys.exit(main())
