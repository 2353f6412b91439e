"""Control: the paper's features and control law (``features``, ``law``), convergence and its
verdicts (``convergence``, ``judge``), the safety envelope and the estimate gate
(``safety``), the fast strategy (``strategy``, ``fast_params``), a job's parameters
(``params``) and the servo loop over the device ports in its steps (``loop``: observe →
judge → command → move → record; what the steps carry in ``steps``, the command step in
``command``, a run's end in ``ending``; ``observe`` is the one acquire-and-estimate every
caller shares). The law and the verdicts are pure functions of numpy arrays; the loop never
knows whether a driver is simulated.

May import: ``server.estimation``, ``server.devices``, ``server.geometry``, ``server.core``.
Never the store, the rigs, the application layer or the API.
"""
