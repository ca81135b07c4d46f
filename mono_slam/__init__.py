"""mono-slam: the front end (``mono_slam.frontend``: images to up-to-scale camera poses,
the inverse-depth EKF MonoSLAM among the pose sources) and the application on top of
everything (``mono_slam.app``: the command line, the pipeline recipe, batch, config).

Importing the front end does not import the application (typer, rich, ray)."""
