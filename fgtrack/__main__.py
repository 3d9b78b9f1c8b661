import sys

from fgtrack.cli import main

sys.exit(main())
