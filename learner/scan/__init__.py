"""The autonomous scan (Algorithm 1): hand-eye calibration, S1 positioning, S2 enBIP imitation."""

from learner.scan.calibration import (
    CalibrationError,
    HandEyeCalibration,
    MarkerSpec,
    calibrate,
    calibration_poses,
    detect_markers,
    solve_eye_to_hand,
)
from learner.scan.outcome import PROTECTIVE_STOPS, Outcome, ScanResult, Stage, TickReport
from learner.scan.policy import ScanConfig, ScanPolicy, contact_force, limit_step, run_policy
from learner.scan.s1 import (
    LANDMARK_IDS,
    Landmarks,
    MarkerNotFound,
    PathOffPhantom,
    SearchPath,
    find_landmarks,
    plan_search_path,
    switch_condition,
)
from learner.scan.s2 import (
    Imitation,
    ScanModel,
    ScanModelError,
    Strategy,
    observed_mask,
)

__all__ = [
    "LANDMARK_IDS",
    "PROTECTIVE_STOPS",
    "CalibrationError",
    "HandEyeCalibration",
    "Imitation",
    "Landmarks",
    "MarkerNotFound",
    "MarkerSpec",
    "Outcome",
    "PathOffPhantom",
    "ScanConfig",
    "ScanModel",
    "ScanModelError",
    "ScanPolicy",
    "ScanResult",
    "SearchPath",
    "Stage",
    "Strategy",
    "TickReport",
    "calibrate",
    "calibration_poses",
    "contact_force",
    "detect_markers",
    "find_landmarks",
    "limit_step",
    "observed_mask",
    "plan_search_path",
    "run_policy",
    "solve_eye_to_hand",
    "switch_condition",
]
