"""The pose pipeline's numba kernels (issue 11 point 3), each the twin of a plain numpy or
Open3D implementation in ``server.estimation`` that stays as its test oracle; ``jit`` is the
one decoration they share.

May import: numpy, numba, ``server.estimation.fast`` itself. Nothing of the rest of the
server: the plain implementations import these, not the other way round.
"""
