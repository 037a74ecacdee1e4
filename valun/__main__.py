"""``python -m valun <command>``: the same as the installed ``valun`` command."""
import sys

from valun.cli import main

sys.exit(main())
