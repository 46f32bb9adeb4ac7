"""``python -m pmapnet`` (and ``torchrun -m pmapnet``): the ``pmapnet`` command."""

import sys

from .cli import main

sys.exit(main())
