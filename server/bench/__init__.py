"""The demo (the paper's trials in simulation, with the simulator's ground truth) and the
benchmarks (``pipeline``, ``api``, ``soak``, …) that ``octservo demo`` and ``octservo bench``
run. Consumers of every layer below, never imported by them.

May import anything but ``server.cli``.
"""
