"""`python -m needle_mj.cli`: the same as the `needle-mj` script."""

from needle_mj.cli.app import main

main()
