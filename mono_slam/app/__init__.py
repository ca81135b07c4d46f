"""The application: the command line (``cli``, rendered by ``console``), the recipe of
``mono-slam run`` (``pipeline``), many runs at once (``batch``), and the typed
configuration that ties the layers' own configurations together (``config``)."""
