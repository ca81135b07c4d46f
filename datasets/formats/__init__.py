"""Sequence formats, one file each; every module here is imported by
:func:`datasets.sequence.open_sequence`, and each :class:`~datasets.sequence.Sequence`
subclass it defines registers itself."""
