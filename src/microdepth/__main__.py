import sys

from microdepth.cli import main

# Guarded: worker processes started with "spawn" (``reproduce --jobs N``)
# import this module again under another name and must not run the command.
if __name__ == "__main__":
    sys.exit(main())
