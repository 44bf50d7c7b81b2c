"""Geometry front-ends: laser ring, circle/ellipse and cylinder fits, KISS-ICP, visual velocity.

Every front-end is a pure function or a small class working on numpy arrays (no file I/O);
``pipeodo.app.pipeline`` decodes the log and wires these into the estimator. Modules:

* :mod:`mapping.ring_extract`: laser-ring pixels in a profiling frame (red dominance, sub-pixel).
* :mod:`mapping.ring_triangulate`: fisheye rays intersected with the laser plane (C and B).
* :mod:`mapping.circle_fit`: circle fits and the ring fit in the laser plane -> diameter, offset, tilt.
* :mod:`mapping.ellipse_fit`: direct and geometric ellipse fits (a tilted ring).
* :mod:`mapping.least_squares`: the shared Gauss-Newton, its covariance and input checks.
* :mod:`mapping.cylinder_fit`: LiDAR crop, voxel grid, RANSAC cylinder (numba), regularity R.
* :mod:`mapping.icp`: KISS-ICP scan-to-map increments with a degeneracy-aware covariance.
* :mod:`mapping.klt`, :mod:`mapping.visual_velocity`: KLT flow -> metric body velocity.
* :mod:`mapping.image_quality`: contrast / sharpness / features -> fogged or ok, with hysteresis.

Per profiling frame: ``extract_ring(img, (cx, cy))`` -> ``triangulate_ring(px.uv, camera, plane,
T_BC)`` -> ``fit_ring(ring.plane_xy, laser.stripe_sigma_m)`` (diameter = mean a + b, centre,
tilt candidates; ``plane.directions_to_C`` / ``plane.from_plane`` take them to C).
Per visual frame pair: ``KltTracker.step(img)`` -> ``estimate_body_velocity(uv0, uv1, dt, camera,
wall_B, T_BC, R_B0B1)`` with ``wall_B = wall_from_ring(ring_fit, plane, T_BC, axis_hint_B)``;
``measure(img, n_tracked)`` -> ``ImageQualityMonitor.update(t_ns, metrics)``.
Per LiDAR scan: ``fit_cylinder(points_L)`` (``.transformed(T_BL)``, ``.cov_tilt_offset(basis)``,
gate on ``regularity``, ``origin_inside``) and ``IcpOdometry.register(points_L, T_pred_L0L1)``
(``T_prev_curr``, ``cov`` over [dtheta, dp], ``degenerate`` directions).

Heavy dependencies (cv2, numba, kiss_icp) are imported by the modules that need them, so
``import mapping`` stays light.
"""
