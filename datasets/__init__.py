"""The dataset layer, at the bottom: sequences in through one interface
(``sequence.Sequence``, opened by ``sequence.open_sequence``; one file per format in
``formats``), trajectories in and out (``trajectory``, ``trajio``), and synthetic EuRoC
sequences out (``synthetic``)."""
