"""Map and trajectory readers and writers."""

from mapquality.io.assemble import SHIFT_THRESHOLD_M as SHIFT_THRESHOLD_M
from mapquality.io.assemble import DroppedPointsWarning as DroppedPointsWarning
from mapquality.io.assemble import assemble_map as assemble_map
from mapquality.io.assemble import choose_origin as choose_origin
from mapquality.io.las import read_las as read_las
from mapquality.io.lzf import lzf_decompress as lzf_decompress
from mapquality.io.maps import LENGTH_UNITS as LENGTH_UNITS
from mapquality.io.maps import READ_EXTENSIONS as READ_EXTENSIONS
from mapquality.io.maps import UNITS_CHOICES as UNITS_CHOICES
from mapquality.io.maps import WRITE_EXTENSIONS as WRITE_EXTENSIONS
from mapquality.io.maps import check_units as check_units
from mapquality.io.maps import conversion_notice as conversion_notice
from mapquality.io.maps import coordinate_resolution_notice as coordinate_resolution_notice
from mapquality.io.maps import dropped_notice as dropped_notice
from mapquality.io.maps import in_metres as in_metres
from mapquality.io.maps import read_map as read_map
from mapquality.io.maps import reading_notices as reading_notices
from mapquality.io.maps import time_resolution_notice as time_resolution_notice
from mapquality.io.maps import unit_undeclared as unit_undeclared
from mapquality.io.maps import write_map as write_map
from mapquality.io.npz import read_npz as read_npz
from mapquality.io.npz import write_npz as write_npz
from mapquality.io.pcd import read_pcd as read_pcd
from mapquality.io.ply import read_ply as read_ply
from mapquality.io.ply import write_ply as write_ply
from mapquality.io.scans import assemble_scans as assemble_scans
from mapquality.io.scans import read_scans as read_scans
from mapquality.io.scans import scan_paths as scan_paths
from mapquality.io.times import TIME_FIELD_CANDIDATES as TIME_FIELD_CANDIDATES
from mapquality.io.times import detect_time_unit as detect_time_unit
from mapquality.io.times import find_time_field as find_time_field
from mapquality.io.times import to_seconds as to_seconds
from mapquality.io.trajectory import read_trajectory as read_trajectory
from mapquality.io.trajectory import rotation_to_quat_xyzw as rotation_to_quat_xyzw
from mapquality.io.trajectory import write_trajectory as write_trajectory

__all__ = [
    "LENGTH_UNITS",
    "READ_EXTENSIONS",
    "SHIFT_THRESHOLD_M",
    "TIME_FIELD_CANDIDATES",
    "UNITS_CHOICES",
    "WRITE_EXTENSIONS",
    "DroppedPointsWarning",
    "assemble_map",
    "assemble_scans",
    "check_units",
    "choose_origin",
    "conversion_notice",
    "coordinate_resolution_notice",
    "detect_time_unit",
    "dropped_notice",
    "find_time_field",
    "in_metres",
    "lzf_decompress",
    "read_las",
    "read_map",
    "read_npz",
    "read_pcd",
    "read_ply",
    "read_scans",
    "read_trajectory",
    "reading_notices",
    "rotation_to_quat_xyzw",
    "scan_paths",
    "time_resolution_notice",
    "to_seconds",
    "unit_undeclared",
    "write_map",
    "write_npz",
    "write_ply",
    "write_trajectory",
]
