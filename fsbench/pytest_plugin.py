"""fsbench's pytest plugin (registered through the ``pytest11`` entry point): fixtures for method authors."""
