"""mono-slam: the command line (``cli``) and the inverse-depth MonoSLAM front end (issue 4;
so far its building blocks: ``geometry``, ``state``, ``matching``)."""
