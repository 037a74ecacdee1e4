"""The top layer of Valun: the ``valun`` command (``valun.cli``) and its benchmark
registry (``valun.bench``). They name every service and simulator, so they sit above
everything: nothing in shared/, services/ or simulators/ imports this package.

Layers, each importing only those below it (tests/test_layers.py checks it):
valun (command registry) > simulators (may use service cores) > services > shared.
"""
