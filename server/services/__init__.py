"""The application layer: what runs jobs, owns the rig and feeds the scene, beneath the API and
used by the CLI and the benchmarks as well. No web framework here.

The use cases the API's routes call (``repositioning``: start and stop a servo job;
``biopsies``: acquire one, lay a follow-up on its reference; ``robot`` and ``robot_audit``:
the robot's commands; ``placement``: the simulator's; ``downloads``: a biopsy's files as
chunks), a job's reads from the runner's memory or the store (``job_reads``), and what they
share: their refusals (``errors``, which the API maps to problems), what they see of the
server (``context``), rows by id (``lookups``) and the free-space check (``space``). Beneath
them the job runner (``runner``: one servo loop per rig in a worker thread, its records held
in memory and written by the store writer), the job records and events (``job_records``,
``events``), the live 3D scene (``scene``, ``scene_seed``, ``viser_guard``), the metrics
(``metrics``), slices and comparisons of stored biopsies (``slices``, ``aligned``,
``comparison``), the simulator's meshes (``meshes``) and the server's settings
(``settings``).

May import: ``server.rigs``, ``server.calibration``, ``server.servo``, ``server.estimation``,
``server.store``, ``server.devices``, ``server.geometry``, ``server.core``. Never
``server.api`` (HTTP maps these to problems and responses, not the other way round).
"""
