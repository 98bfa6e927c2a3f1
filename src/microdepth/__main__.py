import sys

from microdepth.cli import main

sys.exit(main())
