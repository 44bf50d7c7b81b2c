"""The check's thresholds, each written once (docs/profile.md, "Verdicts", says why each is what it is).

The source-monitor thresholds (rate, gaps, saturation) are the robot description's
``[health.check]`` section (:class:`pipeodo.core.health_config.SourceMonitorConfig`), not constants here."""

#: the camera is degraded when the laser ring is lost in more than this fraction of profiling frames
MAX_RING_LOST_FRACTION = 0.05
#: an encoder is degraded when it loses more than this fraction of its expected frames
MAX_CAN_LOST_FRACTION = 0.05
#: ... or garbles more than this fraction of them
MAX_CAN_GARBLED_FRACTION = 0.01
#: the encoders are degraded when the bus's error frames exceed this fraction of the expected frames
MAX_CAN_ERROR_FRAME_FRACTION = 0.01
#: IMU samples checked together (vectorised)
IMU_BLOCK = 4096
#: a dislocation is confirmed by a diameter step of at least this fraction of the nominal diameter
DIAMETER_STEP_FRACTION = 0.005
#: coarse ring spacing: the crawler moves D / RING_SPACING_DIVISOR between coarse rings at most
RING_SPACING_DIVISOR = 12.0
#: under this fraction of the ring spacing (D/48) moved the crawler is at a stop: the coarse pass
#: takes a ring only every STOP_STRIDE_FACTOR x stride frames, the map takes no ring
STOP_MOVE_FRACTION = 0.25
STOP_STRIDE_FACTOR = 8
#: profiling frames without a ring closer than this many coarse strides (and [health.check] gap_min_s) are one interval
RING_LOST_GAP_STRIDES = 3.0
#: elbow spans bridged by dead reckoning are widened by D plus this, m
BRIDGE_MARGIN_M = 0.3
#: chainage of the trajectory: positions thinned to this step, m (as mapping.profile.chainage_at)
CHAINAGE_STEP_M = 0.1
#: the path of the report and the GeoJSON on a chainage grid of this step, m
PATH_STEP_M = 0.05
#: every n-th visual frame goes to the fog monitor
FOG_FRAME_STRIDE = 3


def diameter_step_floor_mm(diameter_m: float) -> float:
    """Smallest diameter step (mm) that confirms a dislocation in a pipe of ``diameter_m``."""
    return 1e3 * DIAMETER_STEP_FRACTION * diameter_m


def lateral_only(defect, diameter_m: float) -> bool:
    """A dislocation seen as a lateral step of the ring centres without a diameter step: on an
    estimated trajectory the estimate's own lateral jumps look the same, so it is not confirmed."""
    return defect.kind == "dislocation" and abs(defect.diameter_step_mm or 0.0) < diameter_step_floor_mm(diameter_m)


def confirmed_dislocation(defect, diameter_m: float) -> bool:
    """A dislocation with a diameter step (a joint, whatever the trajectory)."""
    return defect.kind == "dislocation" and not lateral_only(defect, diameter_m)


#: wheel odometry is stuck when one non-zero twist repeats exactly for this long (a twist at rest
#: repeats zeros legitimately; a steady speed from coarse ticks may repeat for a few periods)
TWIST_STUCK_S = 2.0
