import sys

from safedrl.cli import main

sys.exit(main())
