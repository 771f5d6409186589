"""``python -m services`` runs the ``spbtrack`` command."""

import sys

from services.cli import main

sys.exit(main())
