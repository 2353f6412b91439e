"""Estimation: the pose pipeline, one C-scan to ``T_oct_sample`` (SPEC §2; paper II-B).

Surface (``surface``), segmentation with the platform's plane (``segmentation``,
``platform_plane``), the PCA frame, ICP and its parts (``icp``, ``icp_pose``, ``icp_size``,
``icp_scale``, ``icp_tukey``, ``icp_normals``), the estimator that chains them (``estimator``)
and the check that an estimate matched its reference (``verify``). Pure functions and small
objects on numpy arrays: no device is driven here and no time passes on a rig. The numba
twins of the hot steps live side by side under ``fast/`` with the one jit helper
(``fast.jit``); each plain implementation stays as the test oracle of its twin.

May import: ``server.devices.interfaces`` (the ``Volume`` it reads), ``server.geometry``,
``server.core``. Never the servo loop, the store, the API or the application layer.
"""
