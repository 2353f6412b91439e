"""The test suites' helper kits: a real server in a subprocess (``served``), the app in
process (``api_testkit``, ``console_testkit``), the fault suites' tools (``faults_kit``,
``flood_kit``, ``cable``, ``seccomp_kit``, ``pg_server``), synthetic data (``synth``,
``adversarial_kit``, ``kinematic``, ``store_kit``) and the fake Thorlabs SDK
(``fake_pyspectralradar``). Imported as ``kits.<name>`` (``tests/`` is on the path)."""
