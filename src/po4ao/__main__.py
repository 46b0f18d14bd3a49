import sys

from po4ao.cli import main

sys.exit(main())
