"""``python -m mono_slam``: the same command line as ``mono-slam``."""

from mono_slam.cli_entry import main

main()
