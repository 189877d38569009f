import sys

from pointsss.cli.main import main

sys.exit(main())
