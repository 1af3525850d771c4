import sys

from avapp.training.cli import main

sys.exit(main())
