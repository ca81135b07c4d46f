"""The front end: a sequence's images to up-to-scale camera poses ``sTc``.

``sources`` is the interface every pose source implements (and their registry); ``slam``
is the paper's, the inverse-depth EKF MonoSLAM with 1-point RANSAC (Civera et al. 2008,
2010), built from ``geometry``, ``state``, ``matching``, ``patches`` and ``tracker``;
``colmap`` is pycolmap's incremental SfM; ``overlay`` draws what the tracker saw."""
