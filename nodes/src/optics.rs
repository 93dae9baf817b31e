//! Shared optics: Fresnel transmittance and the measured materials of Jensen et al. 2001.

/// The version of Fresnel terms, the dipole and the measured materials: composed into the version of every kind that runs this code;
/// bump it when a change here changes any result.
pub const VERSION: u32 = 1;

/// The relative index of refraction every node accepts: where the polynomial diffuse
/// Fresnel reflectance Fdr of Jensen et al., which the dipole needs, stays in (0, 1).
pub const ETA_RANGE: std::ops::RangeInclusive<f64> = 1.0..=3.0;

/// Why `eta` is not in [`ETA_RANGE`], if it is not.
pub fn eta_problem(eta: f64) -> Option<String> {
    (!(eta.is_finite() && ETA_RANGE.contains(&eta))).then(|| {
        format!(
            "the relative index of refraction must be in [{}, {}] (where the dipole's diffuse Fresnel fit holds), \
             got {eta}",
            ETA_RANGE.start(),
            ETA_RANGE.end()
        )
    })
}

/// `eta` if it is in [`ETA_RANGE`]; otherwise an error naming the parameter, or the input
/// port when `from_input`, called `name`.
pub fn check_eta(eta: f64, name: &str, from_input: bool) -> Result<f64, NodeError> {
    match eta_problem(eta) {
        None => Ok(eta),
        Some(m) if from_input => Err(NodeError::input(name, m)),
        Some(m) => Err(NodeError::param(name, m)),
    }
}

use bssrdf_api::{DipoleParams, NodeError};

/// Unpolarised Fresnel transmittance from air (index 1) into a medium of relative index
/// `eta`, for a ray making angle acos(cos_i) with the normal: 1 - (rs^2 + rp^2) / 2.
/// Symmetric use on exit is the paper's Ft(eta, c); `cos_i` is clamped to [0, 1].
pub fn fresnel_transmittance(eta: f64, cos_i: f64) -> f64 {
    let cos_i = cos_i.clamp(0.0, 1.0);
    if (eta - 1.0).abs() < 1e-12 {
        return 1.0;
    }
    let sin_t2 = (1.0 - cos_i * cos_i) / (eta * eta);
    if sin_t2 >= 1.0 {
        return 0.0;
    }
    let cos_t = (1.0 - sin_t2).sqrt();
    let rs = (cos_i - eta * cos_t) / (cos_i + eta * cos_t);
    let rp = (eta * cos_i - cos_t) / (eta * cos_i + cos_t);
    1.0 - 0.5 * (rs * rs + rp * rp)
}

/// A measured material: reduced scattering and absorption coefficients in 1/mm, R G B.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Material {
    pub name: &'static str,
    pub sigma_s_prime: [f64; 3],
    pub sigma_a: [f64; 3],
}

impl Material {
    /// The dipole of each channel at relative index `eta`.
    pub fn dipoles(&self, eta: f64) -> [DipoleParams; 3] {
        std::array::from_fn(|c| DipoleParams { sigma_s_prime: self.sigma_s_prime[c], sigma_a: self.sigma_a[c], eta })
    }
}

/// Jensen, Marschner, Levoy, Hanrahan 2001, Table (sigma_s' and sigma_a in 1/mm).
pub const MATERIALS: &[Material] = &[
    Material { name: "apple", sigma_s_prime: [2.29, 2.39, 1.97], sigma_a: [0.0030, 0.0034, 0.046] },
    Material { name: "chicken1", sigma_s_prime: [0.15, 0.21, 0.38], sigma_a: [0.015, 0.077, 0.19] },
    Material { name: "chicken2", sigma_s_prime: [0.19, 0.25, 0.32], sigma_a: [0.018, 0.088, 0.20] },
    Material { name: "cream", sigma_s_prime: [7.38, 5.47, 3.15], sigma_a: [0.0002, 0.0028, 0.0163] },
    Material { name: "ketchup", sigma_s_prime: [0.18, 0.07, 0.03], sigma_a: [0.061, 0.97, 1.45] },
    Material { name: "marble", sigma_s_prime: [2.19, 2.62, 3.00], sigma_a: [0.0021, 0.0041, 0.0071] },
    Material { name: "potato", sigma_s_prime: [0.68, 0.70, 0.55], sigma_a: [0.0024, 0.0090, 0.12] },
    Material { name: "skimmilk", sigma_s_prime: [0.70, 1.22, 1.90], sigma_a: [0.0014, 0.0025, 0.0142] },
    Material { name: "skin1", sigma_s_prime: [0.74, 0.88, 1.01], sigma_a: [0.032, 0.17, 0.48] },
    Material { name: "skin2", sigma_s_prime: [1.09, 1.59, 1.79], sigma_a: [0.013, 0.070, 0.145] },
    Material { name: "wholemilk", sigma_s_prime: [2.55, 3.21, 3.77], sigma_a: [0.0011, 0.0024, 0.014] },
];

/// Look a material up by its lower-case name.
pub fn material(name: &str) -> Option<&'static Material> {
    MATERIALS.iter().find(|m| m.name == name)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fresnel_is_one_when_index_matched_and_drops_at_grazing() {
        assert_eq!(fresnel_transmittance(1.0, 0.3), 1.0);
        let normal = fresnel_transmittance(1.3, 1.0);
        // (eta-1)^2/(eta+1)^2 reflected at normal incidence.
        assert!((normal - (1.0 - (0.3f64 / 2.3).powi(2))).abs() < 1e-12);
        assert!(fresnel_transmittance(1.3, 0.05) < normal);
        assert_eq!(fresnel_transmittance(1.3, 0.0), 0.0);
    }

    #[test]
    fn material_table_has_the_eleven_measured_materials() {
        assert_eq!(MATERIALS.len(), 11);
        let apple = material("apple").unwrap();
        assert!((apple.dipoles(1.3)[2].reduced_albedo() - 0.9772).abs() < 1e-3);
    }
}
