"""`python -m ddeval` runs the command-line interface."""
import sys

from ddeval.cli import main

sys.exit(main())
