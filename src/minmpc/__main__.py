import sys

from minmpc.cli import main

sys.exit(main())
