"""The dataset layer: EuRoC ASL folders in (``euroc``), trajectories in and out (``trajectory``,
``trajio``), and synthetic EuRoC sequences out (``synthetic``)."""
