"""``python -m nacnet ...`` (also what ``torchrun -m nacnet train ...`` runs)."""

import sys

from nacnet.cli import main

if __name__ == "__main__":
    sys.exit(main())
