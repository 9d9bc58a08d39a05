import sys

from mlrecon.cli import main

sys.exit(main())
