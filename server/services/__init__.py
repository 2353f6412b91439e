"""The application layer: what runs jobs, owns the rig and feeds the scene, beneath the API and
used by the CLI and the benchmarks as well. No web framework here.

The job runner (``runner``: one servo loop per rig in a worker thread, its records held in
memory and written by the store writer), the job records and events (``job_records``,
``events``), the live 3D scene (``scene``, ``scene_seed``, ``viser_guard``), the metrics
(``metrics``), slices and comparisons of stored biopsies (``slices``, ``aligned``,
``comparison``), the simulator's meshes (``meshes``) and the server's settings
(``settings``).

May import: ``server.rigs``, ``server.calibration``, ``server.servo``, ``server.estimation``,
``server.store``, ``server.devices``, ``server.geometry``, ``server.core``. Never
``server.api`` (HTTP maps these to problems and responses, not the other way round).
"""
