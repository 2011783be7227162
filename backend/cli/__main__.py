"""`python -m backend.cli`: the same as `piezo-console`."""

import sys

from backend.cli import main

sys.exit(main())
