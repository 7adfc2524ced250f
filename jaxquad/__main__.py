"""`python -m jaxquad ...`: the command line (jaxquad.app.cli)."""

import sys

from jaxquad.app.cli import main

sys.exit(main())
