"""The simulated real process: mechanistic SAG mill, DCS loops, disturbances, sensors, historian.

:func:`load_plant` loads a simulated plant (``config/plants/<name>/`` or a plant directory) as a
:class:`PlantSpec`: its simulation config, its supervisory control and its historian's tag map.
"""

from sagtwin_ros.plant.spec import (
    DEFAULT_PLANT,
    PlantSpec,
    load_plant,
    plant_directory,
    plant_names,
    plants_dir,
)

__all__ = ["DEFAULT_PLANT", "PlantSpec", "load_plant", "plant_directory", "plant_names", "plants_dir"]
