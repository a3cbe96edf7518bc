//! Terrain along the course: patches by path distance and an optional rock field.

use super::{Rocks, Terrain};

/// One stretch of terrain, from `start_m` to the next patch's start.
#[derive(Debug, Clone, PartialEq)]
pub struct Patch {
    /// Path distance where this patch begins [m].
    pub start_m: f64,
    pub terrain: Terrain,
}

/// The terrain the vehicle drives over, as a function of path distance.
///
/// Patches are sorted by `start_m`; the first patch also covers distances before its start
/// (the vehicle starts at 0 and may roll back a little).
#[derive(Debug, Clone, PartialEq)]
pub struct TerrainProfile {
    patches: Vec<Patch>,
    rocks: Option<Rocks>,
    name: String,
}

/// Why a list of patches is not a profile.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ProfileError {
    #[error("a terrain profile needs at least one patch")]
    Empty,
    #[error(
        "patch {index}: start_m = {start_m} must be finite and greater than the previous patch's"
    )]
    Unordered { index: usize, start_m: f64 },
}

impl TerrainProfile {
    /// The same terrain everywhere.
    pub fn uniform(terrain: Terrain) -> Self {
        Self {
            patches: vec![Patch {
                start_m: 0.0,
                terrain,
            }],
            rocks: None,
            name: String::new(),
        }
    }

    /// Patches sorted by strictly increasing `start_m`.
    pub fn from_patches(patches: Vec<Patch>) -> Result<Self, ProfileError> {
        if patches.is_empty() {
            return Err(ProfileError::Empty);
        }
        for (i, p) in patches.iter().enumerate() {
            let ok = p.start_m.is_finite() && (i == 0 || p.start_m > patches[i - 1].start_m);
            if !ok {
                return Err(ProfileError::Unordered {
                    index: i,
                    start_m: p.start_m,
                });
            }
        }
        Ok(Self {
            patches,
            rocks: None,
            name: String::new(),
        })
    }

    /// Adds a rock field over the whole profile.
    pub fn with_rocks(mut self, rocks: Rocks) -> Self {
        self.rocks = Some(rocks);
        self
    }

    /// Labels the profile (the preset name, for reports).
    pub fn with_name(mut self, name: impl Into<String>) -> Self {
        self.name = name.into();
        self
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    pub fn patches(&self) -> &[Patch] {
        &self.patches
    }

    pub fn rocks(&self) -> Option<&Rocks> {
        self.rocks.as_ref()
    }

    /// Index of the patch under path distance `distance_m` (bounded by the patch count).
    #[inline]
    pub fn patch_index(&self, distance_m: f64) -> usize {
        let mut i = self.patches.len() - 1;
        // NaN compares false and falls through to the first patch
        while i > 0 && (distance_m.is_nan() || distance_m < self.patches[i].start_m) {
            i -= 1;
        }
        i
    }

    /// Ground height [m] at `distance_m` (0 without rocks).
    #[inline]
    pub fn height_m(&self, distance_m: f64) -> f64 {
        match &self.rocks {
            Some(r) => r.height_m(distance_m),
            None => 0.0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::{RigidGround, soils};
    use super::*;

    #[test]
    fn patches_are_found_by_distance() {
        let soil = soils::by_name("lete_sand").unwrap();
        let p = TerrainProfile::from_patches(vec![
            Patch {
                start_m: 0.0,
                terrain: Terrain::Rigid(RigidGround::default()),
            },
            Patch {
                start_m: 50.0,
                terrain: Terrain::Deformable(soil),
            },
            Patch {
                start_m: 80.0,
                terrain: Terrain::Rigid(RigidGround::default()),
            },
        ])
        .unwrap();
        assert_eq!(p.patch_index(-1.0), 0);
        assert_eq!(p.patch_index(49.999), 0);
        assert_eq!(p.patch_index(50.0), 1);
        assert_eq!(p.patch_index(79.0), 1);
        assert_eq!(p.patch_index(1e9), 2);
        assert_eq!(p.patch_index(f64::NAN), 0);
        assert_eq!(p.height_m(10.0), 0.0);
    }

    #[test]
    fn bad_patch_lists_are_rejected() {
        assert_eq!(
            TerrainProfile::from_patches(vec![]),
            Err(ProfileError::Empty)
        );
        let t = Terrain::Rigid(RigidGround::default());
        let e = TerrainProfile::from_patches(vec![
            Patch {
                start_m: 0.0,
                terrain: t,
            },
            Patch {
                start_m: 0.0,
                terrain: t,
            },
        ]);
        assert_eq!(
            e,
            Err(ProfileError::Unordered {
                index: 1,
                start_m: 0.0
            })
        );
    }
}
