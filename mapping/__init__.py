"""Geometry front-ends: laser ring, circle/ellipse and cylinder fits, KISS-ICP, visual velocity.

Every front-end is a pure function or a small class working on numpy arrays (no file I/O);
``pipeodo.pipeline`` decodes the log and wires these into the estimator. Modules:

* :mod:`mapping.ring_extract`: laser-ring pixels in a profiling frame (red dominance, sub-pixel).
* :mod:`mapping.ring_triangulate`: fisheye rays intersected with the laser plane (C and B).
* :mod:`mapping.circle_fit`: circle / ellipse fits in the laser plane -> diameter, offset, tilt.
* :mod:`mapping.cylinder_fit`: LiDAR crop, voxel grid, RANSAC cylinder (numba), regularity R.
* :mod:`mapping.icp`: KISS-ICP scan-to-map increments with a degeneracy-aware covariance.
* :mod:`mapping.klt`, :mod:`mapping.visual_velocity`: KLT flow -> metric body velocity.
* :mod:`mapping.image_quality`: contrast / sharpness / features -> fogged or ok, with hysteresis.

Heavy dependencies (cv2, numba, kiss_icp) are imported by the modules that need them, so
``import mapping`` stays light.
"""
