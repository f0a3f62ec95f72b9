import sys
from armcal.cli import main

sys.exit(main())
