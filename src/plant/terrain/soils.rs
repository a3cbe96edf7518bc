//! The soil catalogue: every soil of `configs/soils.csv` (Wong, *Theory of Ground Vehicles*,
//! Table 2.3, and Project Chrono's SCM presets), selectable by name.
//!
//! The CSV is embedded in the binary with `include_str!` so the catalogue does not depend on
//! the working directory; custom soils come from `terrains.toml` (see [`super::catalog`]).

use std::sync::OnceLock;

use super::Soil;

/// The embedded soil table (a copy of the project's reference data).
pub const SOILS_CSV: &str = include_str!("../../../configs/soils.csv");

/// One named soil of the catalogue.
#[derive(Debug, Clone, PartialEq)]
pub struct SoilEntry {
    pub name: String,
    pub soil: Soil,
    /// Where the figures come from.
    pub source: String,
}

/// All soils of the embedded table, in file order.
pub fn catalog() -> &'static [SoilEntry] {
    static CATALOG: OnceLock<Vec<SoilEntry>> = OnceLock::new();
    CATALOG.get_or_init(|| {
        // The table is part of the source tree and covered by a unit test; a malformed copy is
        // a build defect, not user input.
        parse_csv(SOILS_CSV).expect("configs/soils.csv embedded in the binary is malformed")
    })
}

/// The soil called `name`, if the catalogue has it.
pub fn by_name(name: &str) -> Option<Soil> {
    catalog().iter().find(|e| e.name == name).map(|e| e.soil)
}

/// The names of all catalogue soils, in file order.
pub fn names() -> Vec<&'static str> {
    catalog().iter().map(|e| e.name.as_str()).collect()
}

/// Parses the soil table: `#` comment lines, a header
/// `name,n,k_c,k_phi,c,phi_deg,K,source`, then one soil per line (SI units).
pub fn parse_csv(text: &str) -> Result<Vec<SoilEntry>, String> {
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty() && !l.trim_start().starts_with('#'));
    let (_, header) = lines.next().ok_or("no header line")?;
    let expected = "name,n,k_c,k_phi,c,phi_deg,K,source";
    if header.trim() != expected {
        return Err(format!("header must be `{expected}`, found `{header}`"));
    }
    let mut out: Vec<SoilEntry> = Vec::new();
    for (i, line) in lines {
        let fields: Vec<&str> = line.splitn(8, ',').map(str::trim).collect();
        if fields.len() != 8 {
            return Err(format!(
                "line {}: expected 8 fields, found {}",
                i + 1,
                fields.len()
            ));
        }
        let num = |k: usize| -> Result<f64, String> {
            fields[k]
                .parse::<f64>()
                .map_err(|e| format!("line {}: field {}: {e}", i + 1, k + 1))
        };
        let soil = Soil {
            n: num(1)?,
            k_c: num(2)?,
            k_phi: num(3)?,
            c_pa: num(4)?,
            phi_deg: num(5)?,
            k_shear_m: num(6)?,
        };
        soil.check().map_err(|e| format!("line {}: {e}", i + 1))?;
        if out.iter().any(|e| e.name == fields[0]) {
            return Err(format!("line {}: duplicate soil `{}`", i + 1, fields[0]));
        }
        out.push(SoilEntry {
            name: fields[0].to_string(),
            soil,
            source: fields[7].to_string(),
        });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_soil_of_the_table_loads() {
        let names = names();
        assert_eq!(names.len(), 18);
        assert_eq!(names[0], "chrono_scm_mid");
        for n in [
            "chrono_scm_mid",
            "lete_sand",
            "north_gower_clayey_loam_46",
            "snow_sweden",
        ] {
            assert!(by_name(n).is_some(), "{n}");
        }
        assert!(by_name("moon_dust").is_none());
        let lete = by_name("lete_sand").unwrap();
        assert_eq!(lete.n, 0.79);
        assert_eq!(lete.k_c, 102e3);
        assert_eq!(lete.k_phi, 5301e3);
        assert_eq!(lete.c_pa, 1.3e3);
        assert_eq!(lete.phi_deg, 31.1);
        assert_eq!(lete.k_shear_m, 0.012);
    }

    #[test]
    fn embedded_copy_matches_the_shipped_file() {
        let shipped =
            std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/configs/soils.csv"))
                .unwrap();
        assert_eq!(shipped, SOILS_CSV);
    }

    #[test]
    fn malformed_tables_are_rejected() {
        assert!(parse_csv("a,b\n").is_err());
        let h = "name,n,k_c,k_phi,c,phi_deg,K,source\n";
        assert!(parse_csv(&format!("{h}x,1,2,3\n")).is_err());
        assert!(parse_csv(&format!("{h}x,1.1,0,2e6,0,30,zero,src\n")).is_err());
        assert!(
            parse_csv(&format!(
                "{h}x,1.1,0,2e6,0,30,0.01,s\nx,1.1,0,2e6,0,30,0.01,s\n"
            ))
            .is_err()
        );
        assert!(parse_csv(&format!("{h}x,3.5,0,2e6,0,30,0.01,s\n")).is_err());
    }
}
