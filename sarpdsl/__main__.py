import sys

from sarpdsl.cli import main

sys.exit(main())
