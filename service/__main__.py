"""``python -m service`` is ``mvs2d-serve``."""

import sys

from service.cli import main

sys.exit(main())
