//! Node kinds of the `prepare` stage: cleaning the photograph before assembly (Section 3.1).
//!
//! - [`clean_matte`]: a matte without stray specks and pinholes, for one solid object.
//! - [`remove_highlights`]: the usable set I ⊆ O without specular highlights.
//! - [`subtract_indirect`]: the darkest object pixel subtracted from I as indirect light.

use bssrdf_api::Registry;

pub mod clean_matte;
pub mod remove_highlights;
pub mod subtract_indirect;

pub fn register(registry: &mut Registry) {
    registry.register(clean_matte::CleanMatte);
    registry.register(remove_highlights::RemoveHighlights);
    registry.register(subtract_indirect::SubtractIndirect);
}
