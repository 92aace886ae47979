"""python -m service.cli: the `deformreg` command."""
import sys

from .main import main

sys.exit(main())
