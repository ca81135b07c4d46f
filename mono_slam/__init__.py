"""mono-slam: the command line (``cli``). The inverse-depth EKF front end is issue 4."""
