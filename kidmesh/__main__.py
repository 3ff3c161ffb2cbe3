import sys

from kidmesh.cli import main

sys.exit(main())
