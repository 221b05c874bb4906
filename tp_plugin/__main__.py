import sys

from tp_plugin.cli.main import main

sys.exit(main())
