import sys

from fusemap.cli import main

sys.exit(main())
