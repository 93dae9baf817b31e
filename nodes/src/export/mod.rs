//! Node kinds of the `export` stage: an estimated material handed to other renderers.
//!
//! - [`export_material`]: a profile's fitted dipoles as a pbrt-v4 subsurface material, a
//!   Mitsuba 3 medium (XML and `mi.load_dict` form), a Blender Principled BSDF script, and the
//!   profile itself sampled as CSV.
//!
//! Exports are save nodes: they return a `files` value that the engine writes under the
//! output folder, so a cached run still writes them.

use bssrdf_api::Registry;

pub mod export_material;
mod formats;
#[cfg(test)]
mod readers;

pub fn register(registry: &mut Registry) {
    registry.register(export_material::ExportMaterial);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pairs::testing::params;

    #[test]
    fn registry_holds_the_export_kinds_with_valid_defaults() {
        let mut registry = Registry::new();
        register(&mut registry);
        assert_eq!(registry.names().collect::<Vec<_>>(), ["export_material"]);
        for node in registry.kinds() {
            assert!(!node.doc().is_empty() && node.version() >= 1, "{}", node.kind());
            for p in node.params() {
                assert_eq!(p.ty.check(&p.default).as_ref(), Ok(&p.default), "{}.{}", node.kind(), p.name);
            }
            node.check_params(&params(node.as_ref(), &[]))
                .unwrap_or_else(|e| panic!("{}: defaults rejected: {e}", node.kind()));
        }
    }
}
