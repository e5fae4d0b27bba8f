"""``python -m tailorme``: the command line (:mod:`tailorme.app.cli`), as ``tailorme``."""

import sys

from .app.cli import main

if __name__ == "__main__":
    sys.exit(main())
