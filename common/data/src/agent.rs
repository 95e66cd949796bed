//! Road-user classes shared by every reader, the generator, the model and the IPC
//! messages. One enum so that a class code means the same thing everywhere.

use std::fmt;
use std::str::FromStr;

/// The seven SinD agent classes. The discriminant is the stable class code used in
/// model embeddings and in `#[repr(C)]` IPC payloads.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize,
)]
#[repr(u8)]
pub enum AgentClass {
    Car = 0,
    Truck = 1,
    Bus = 2,
    Motorcycle = 3,
    Bicycle = 4,
    Tricycle = 5,
    Pedestrian = 6,
}

impl AgentClass {
    /// Number of classes (the size of the type embedding table).
    pub const COUNT: usize = 7;
    /// All classes in code order.
    pub const ALL: [AgentClass; 7] = [
        AgentClass::Car,
        AgentClass::Truck,
        AgentClass::Bus,
        AgentClass::Motorcycle,
        AgentClass::Bicycle,
        AgentClass::Tricycle,
        AgentClass::Pedestrian,
    ];

    /// Stable numeric code (0..7).
    pub fn code(self) -> u8 {
        self as u8
    }

    /// Inverse of [`AgentClass::code`].
    pub fn from_code(code: u8) -> Option<Self> {
        Self::ALL.get(code as usize).copied()
    }

    /// The canonical spelling SinD uses in `agent_type` / `class` columns.
    pub fn as_str(self) -> &'static str {
        match self {
            AgentClass::Car => "car",
            AgentClass::Truck => "truck",
            AgentClass::Bus => "bus",
            AgentClass::Motorcycle => "motorcycle",
            AgentClass::Bicycle => "bicycle",
            AgentClass::Tricycle => "tricycle",
            AgentClass::Pedestrian => "pedestrian",
        }
    }

    /// True for the vehicle classes (everything but pedestrians).
    pub fn is_vehicle(self) -> bool {
        self != AgentClass::Pedestrian
    }
}

impl fmt::Display for AgentClass {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Error for a class name that matches none of the known spellings.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "unknown agent class {0:?} (expected car, truck, bus, motorcycle, bicycle, tricycle or pedestrian)"
)]
pub struct UnknownClass(pub String);

impl FromStr for AgentClass {
    type Err = UnknownClass;

    /// Accepts the dataset's spelling variants: any case, surrounding blanks,
    /// plurals ("cars", "buses") and the "pedestrain" typo of the SinD files.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let t = s.trim().to_ascii_lowercase();
        let c = match t.as_str() {
            "car" | "cars" => AgentClass::Car,
            "truck" | "trucks" => AgentClass::Truck,
            "bus" | "buses" | "busses" => AgentClass::Bus,
            "motorcycle" | "motorcycles" | "motorbike" | "motor" => AgentClass::Motorcycle,
            "bicycle" | "bicycles" | "bike" | "cyclist" => AgentClass::Bicycle,
            "tricycle" | "tricycles" => AgentClass::Tricycle,
            "pedestrian" | "pedestrians" | "pedestrain" | "pedestrains" | "ped" => {
                AgentClass::Pedestrian
            }
            _ => return Err(UnknownClass(s.to_string())),
        };
        Ok(c)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spellings() {
        assert_eq!(
            "pedestrain".parse::<AgentClass>().unwrap(),
            AgentClass::Pedestrian
        );
        assert_eq!(" Buses ".parse::<AgentClass>().unwrap(), AgentClass::Bus);
        assert!("tank".parse::<AgentClass>().is_err());
        for c in AgentClass::ALL {
            assert_eq!(c.as_str().parse::<AgentClass>().unwrap(), c);
            assert_eq!(AgentClass::from_code(c.code()), Some(c));
        }
        assert_eq!(AgentClass::from_code(7), None);
    }
}
