//! Class sets of the supported data sets: names, colours, and how raw label values map to
//! training ids. Pure tables; no I/O.

/// The ignore index: pixels with this label carry no loss and are left out of every metric.
pub const IGNORE: u8 = 255;

/// One class: its name and its display colour.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ClassInfo {
    /// Name as the data set spells it.
    pub name: &'static str,
    /// Palette colour (R, G, B).
    pub color: [u8; 3],
}

/// A data set's training classes, indexed by training id.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ClassSet {
    /// Short name of the class set (`carla-0.9.13`, `apolloscape`, `cityscapes`).
    pub name: &'static str,
    /// The classes, in training-id order.
    pub classes: &'static [ClassInfo],
}

impl ClassSet {
    /// Number of classes.
    pub fn len(&self) -> usize {
        self.classes.len()
    }

    /// Whether the set is empty (never, for the built-in sets).
    pub fn is_empty(&self) -> bool {
        self.classes.is_empty()
    }

    /// Colour of a training id; the ignore index and unknown ids are black.
    pub fn color(&self, id: u8) -> [u8; 3] {
        self.classes.get(id as usize).map_or([0, 0, 0], |c| c.color)
    }
}

const fn c(name: &'static str, r: u8, g: u8, b: u8) -> ClassInfo {
    ClassInfo { name, color: [r, g, b] }
}

/// The 23 semantic tags of CARLA 0.9.13, in tag order, with CARLA's palette (SPEC.md §6).
pub const CARLA: ClassSet = ClassSet {
    name: "carla-0.9.13",
    classes: &[
        c("Unlabeled", 0, 0, 0),
        c("Building", 70, 70, 70),
        c("Fence", 100, 40, 40),
        c("Other", 55, 90, 80),
        c("Pedestrian", 220, 20, 60),
        c("Pole", 153, 153, 153),
        c("RoadLine", 157, 234, 50),
        c("Road", 128, 64, 128),
        c("SideWalk", 244, 35, 232),
        c("Vegetation", 107, 142, 35),
        c("Vehicles", 0, 0, 142),
        c("Wall", 102, 102, 156),
        c("TrafficSign", 220, 220, 0),
        c("Sky", 70, 130, 180),
        c("Ground", 81, 0, 81),
        c("Bridge", 150, 100, 100),
        c("RailTrack", 230, 150, 140),
        c("GuardRail", 180, 165, 180),
        c("TrafficLight", 250, 170, 30),
        c("Static", 110, 190, 160),
        c("Dynamic", 170, 120, 50),
        c("Water", 45, 60, 150),
        c("Terrain", 145, 170, 100),
    ],
};

/// CARLA 0.9.13 tag ids by name, for code that draws or checks labels.
#[allow(missing_docs)]
pub mod carla {
    pub const UNLABELED: u8 = 0;
    pub const BUILDING: u8 = 1;
    pub const FENCE: u8 = 2;
    pub const OTHER: u8 = 3;
    pub const PEDESTRIAN: u8 = 4;
    pub const POLE: u8 = 5;
    pub const ROAD_LINE: u8 = 6;
    pub const ROAD: u8 = 7;
    pub const SIDEWALK: u8 = 8;
    pub const VEGETATION: u8 = 9;
    pub const VEHICLES: u8 = 10;
    pub const WALL: u8 = 11;
    pub const TRAFFIC_SIGN: u8 = 12;
    pub const SKY: u8 = 13;
    pub const GROUND: u8 = 14;
    pub const BRIDGE: u8 = 15;
    pub const RAIL_TRACK: u8 = 16;
    pub const GUARD_RAIL: u8 = 17;
    pub const TRAFFIC_LIGHT: u8 = 18;
    pub const STATIC: u8 = 19;
    pub const DYNAMIC: u8 = 20;
    pub const WATER: u8 = 21;
    pub const TERRAIN: u8 = 22;
}

/// The 22 training classes of ApolloScape scene parsing, in train-id order, with the
/// colours of ApolloScape's `labels_apollo.py` (`siderwalk` and `vegatation` are spelled
/// correctly here).
pub const APOLLO: ClassSet = ClassSet {
    name: "apolloscape",
    classes: &[
        c("sky", 70, 130, 180),
        c("car", 0, 0, 142),
        c("motorbicycle", 0, 0, 230),
        c("bicycle", 119, 11, 32),
        c("person", 0, 128, 192),
        c("rider", 128, 64, 128),
        c("truck", 128, 0, 192),
        c("bus", 192, 0, 64),
        c("tricycle", 128, 128, 192),
        c("road", 192, 128, 192),
        c("sidewalk", 192, 128, 64),
        c("traffic_cone", 0, 0, 64),
        c("road_pile", 0, 0, 192),
        c("fence", 64, 64, 128),
        c("traffic_light", 192, 64, 128),
        c("pole", 192, 128, 128),
        c("traffic_sign", 0, 64, 64),
        c("wall", 192, 192, 128),
        c("dustbin", 64, 0, 192),
        c("billboard", 192, 0, 192),
        c("building", 192, 0, 128),
        c("vegetation", 128, 128, 64),
    ],
};

/// ApolloScape label ids (the values of a `_bin.png`) and their train ids, after
/// ApolloScape's `labels_apollo.py` (dataset-api): the 22 classes of DATA.md; each
/// `*_group` id maps like its base class there (car_groups 161 → car, motorbicycle_group
/// 162 → motorbicycle, bicycle_group 163 → bicycle, person_group 164 → person,
/// rider_group 165 → rider, truck_group 166 → truck, bus_group 167 → bus,
/// tricycle_group 168 → tricycle); the ids it lists with train id 255 (others 0, rover 1,
/// bridge 98, tunnel 99, overpass 100, unlabeled 255) are [`IGNORE`]. An id it does not
/// list is outside the class map.
pub const APOLLO_IDS: &[(u8, u8)] = &[
    (0, IGNORE),
    (1, IGNORE),
    (17, 0),
    (33, 1),
    (161, 1),
    (34, 2),
    (162, 2),
    (35, 3),
    (163, 3),
    (36, 4),
    (164, 4),
    (37, 5),
    (165, 5),
    (38, 6),
    (166, 6),
    (39, 7),
    (167, 7),
    (40, 8),
    (168, 8),
    (49, 9),
    (50, 10),
    (65, 11),
    (66, 12),
    (67, 13),
    (81, 14),
    (82, 15),
    (83, 16),
    (84, 17),
    (85, 18),
    (86, 19),
    (97, 20),
    (98, IGNORE),
    (99, IGNORE),
    (100, IGNORE),
    (113, 21),
    (255, IGNORE),
];

/// The 19 Cityscapes training classes, in train-id order, with the official colours.
pub const CITYSCAPES: ClassSet = ClassSet {
    name: "cityscapes",
    classes: &[
        c("road", 128, 64, 128),
        c("sidewalk", 244, 35, 232),
        c("building", 70, 70, 70),
        c("wall", 102, 102, 156),
        c("fence", 190, 153, 153),
        c("pole", 153, 153, 153),
        c("traffic light", 250, 170, 30),
        c("traffic sign", 220, 220, 0),
        c("vegetation", 107, 142, 35),
        c("terrain", 152, 251, 152),
        c("sky", 70, 130, 180),
        c("person", 220, 20, 60),
        c("rider", 255, 0, 0),
        c("car", 0, 0, 142),
        c("truck", 0, 0, 70),
        c("bus", 0, 60, 100),
        c("train", 0, 80, 100),
        c("motorcycle", 0, 0, 230),
        c("bicycle", 119, 11, 32),
    ],
};

/// Cityscapes labelIds (0–33, the values of a `_gtFine_labelIds.png`) and their train
/// ids: the 19 classes of DATA.md, every other labelId [`IGNORE`]; 255 is [`IGNORE`] too.
/// A value above 33 (other than 255) is outside the class map.
pub const CITYSCAPES_IDS: &[(u8, u8)] = &[
    (0, IGNORE),
    (1, IGNORE),
    (2, IGNORE),
    (3, IGNORE),
    (4, IGNORE),
    (5, IGNORE),
    (6, IGNORE),
    (7, 0),
    (8, 1),
    (9, IGNORE),
    (10, IGNORE),
    (11, 2),
    (12, 3),
    (13, 4),
    (14, IGNORE),
    (15, IGNORE),
    (16, IGNORE),
    (17, 5),
    (18, IGNORE),
    (19, 6),
    (20, 7),
    (21, 8),
    (22, 9),
    (23, 10),
    (24, 11),
    (25, 12),
    (26, 13),
    (27, 14),
    (28, 15),
    (29, IGNORE),
    (30, IGNORE),
    (31, 16),
    (32, 17),
    (33, 18),
    (255, IGNORE),
];

/// CARLA 0.9.14+ semantic tags (renumbered, 0–28; CARLA's `Docs/ref_sensors.md`, "tags
/// changed from version 0.9.13 to 0.9.14") and the CARLA 0.9.13 class each becomes:
/// rider joins Pedestrian; car, truck, bus, train, motorcycle and bicycle join Vehicles;
/// every other tag has a 0.9.13 namesake. 255 is [`IGNORE`], as in 0.9.13 data; a tag
/// above 28 is outside the class map.
pub const CARLA_0914_TAGS: &[(u8, u8)] = &[
    (0, carla::UNLABELED),
    (1, carla::ROAD),
    (2, carla::SIDEWALK),
    (3, carla::BUILDING),
    (4, carla::WALL),
    (5, carla::FENCE),
    (6, carla::POLE),
    (7, carla::TRAFFIC_LIGHT),
    (8, carla::TRAFFIC_SIGN),
    (9, carla::VEGETATION),
    (10, carla::TERRAIN),
    (11, carla::SKY),
    (12, carla::PEDESTRIAN),
    (13, carla::PEDESTRIAN),
    (14, carla::VEHICLES),
    (15, carla::VEHICLES),
    (16, carla::VEHICLES),
    (17, carla::VEHICLES),
    (18, carla::VEHICLES),
    (19, carla::VEHICLES),
    (20, carla::STATIC),
    (21, carla::DYNAMIC),
    (22, carla::OTHER),
    (23, carla::WATER),
    (24, carla::ROAD_LINE),
    (25, carla::GROUND),
    (26, carla::BRIDGE),
    (27, carla::RAIL_TRACK),
    (28, carla::GUARD_RAIL),
    (255, IGNORE),
];
