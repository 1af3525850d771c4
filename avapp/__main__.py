"""Entry point: ``python -m avapp``."""

import sys

from avapp.main import main

sys.exit(main())
