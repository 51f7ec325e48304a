"""`python -m gateway` is the same as the `hilgw` console script."""

import sys

from gateway.cli import main

sys.exit(main())
