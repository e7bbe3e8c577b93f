import sys

from agents.sweep.cli import main

sys.exit(main())
