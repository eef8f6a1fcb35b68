"""Benchmarks, apart from the product code: each module is run as ``python -m zflock.tools.bench.<name>``
(``sim``, ``analyze``, ``runtime``) and prints a table; results are in ``BENCHMARKS.md``."""
