"""Reflectivity calibration: raw LiDAR intensity to range- and angle-independent reflectivity.

Pure functions on a scan's arrays, its grid and a sensor profile; it imports only
``annotator.core``. numpy, with a small thread pool for the range-image normals; open3d for KNN
normals and nearest-neighbour pairing, matplotlib for plots. The pipeline:

- ``calibrate(scan, profile, projection=...)``: normals from the range image, incidence angle, and per point
  intensity, reflectivity (I R^2 / cos(alpha)^gamma, gamma = 1 unless fitted) and near-range
  reflectivity (also / eta(R)).
- ``collect_samples`` + ``fit_near_range``: the paper's data-driven eta(R) from labelled scans,
  after ``fit_incidence_exponent`` measured gamma; ``NearRangeFit.apply_to(profile)`` writes
  both into a sensor profile.
- ``pair_points`` + ``fit_cross_sensor``: one range-dependent mapping from one sensor's
  intensity to another's raw form, from co-located points of two sensors.
- ``class_statistics`` / ``plot_report``: per-class spread and range dependence, and plots.
"""

from ._cross_sensor import (CrossSensorMap, Pairs, alternate_sectors, fit_cross_sensor, held_out_agreement, pair_points,
                            quaternion_matrix, read_extrinsics, transform_points)
from ._fit import (ClassFit, IncidenceFit, NearRangeFit, Samples, collect_samples, fit_eta_curve,
                   fit_incidence_exponent, fit_near_range)
from ._normals import NormalEstimate, estimate_normals, knn_normals, range_image_normals
from ._reflectivity import RECORD_FIELDS, Calibration, calibrate, check_scan, fit_reflectivity_scale, near_range_eta
from ._report import (ClassStat, class_statistics, coefficient_of_variation, format_table, plot_report, rankdata,
                      robust_cv, spearman)

__all__ = [
    "RECORD_FIELDS", "Calibration", "ClassFit", "ClassStat", "CrossSensorMap", "IncidenceFit",
    "NearRangeFit",
    "NormalEstimate", "Pairs", "Samples",
    "alternate_sectors", "calibrate", "check_scan", "class_statistics", "coefficient_of_variation", "collect_samples",
    "estimate_normals", "fit_cross_sensor", "fit_eta_curve", "fit_incidence_exponent", "fit_near_range", "fit_reflectivity_scale",
    "format_table", "held_out_agreement", "knn_normals", "near_range_eta", "pair_points", "plot_report",
    "quaternion_matrix", "range_image_normals", "rankdata", "read_extrinsics", "robust_cv",
    "spearman", "transform_points",
]
