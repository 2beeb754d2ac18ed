"""`python -m mtpp.report`: the tables (see mtpp.report.build)."""

from mtpp.report.build import main

main()
