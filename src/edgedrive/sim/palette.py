"""The semantic classes of the camera image, one fixed RGB colour each (CityScapes/CARLA colours where
the class exists there)."""

from __future__ import annotations

OFF_ROAD = (81, 0, 81)  # CityScapes "ground"
ROAD = (128, 64, 128)  # CityScapes "road"
LANE_MARKING = (157, 234, 50)  # CARLA "road line"
EGO = (220, 20, 60)  # the agent's own car (CityScapes "person" red: no other class uses it)
VEHICLE = (0, 0, 142)  # CityScapes "car": every other vehicle

CLASSES: dict[str, tuple[int, int, int]] = {
    "off_road": OFF_ROAD,
    "road": ROAD,
    "lane_marking": LANE_MARKING,
    "ego": EGO,
    "vehicle": VEHICLE,
}
