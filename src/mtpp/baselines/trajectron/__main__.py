import sys

from mtpp.baselines.trajectron.run import main

sys.exit(main())
