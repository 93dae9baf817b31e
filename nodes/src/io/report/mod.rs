//! The parts of [`super::save_report`]'s page, so that the node's file reads as the page's
//! outline: the HTML building blocks ([`html`], [`picture`]), the sections ([`sections`],
//! [`lights`], [`records`], [`renders`]) and the style sheet ([`style`]).

mod html;
mod lights;
mod picture;
mod records;
mod renders;
mod sections;
mod style;

#[cfg(test)]
pub(super) use html::decode_base64;
pub(super) use html::{esc, section};
pub(super) use lights::light_section;
pub(super) use picture::MAX_DISPLAY_SIDE;
pub(super) use records::{record_html, true_dipoles, truth_html};
pub(super) use renders::render_section;
pub(super) use sections::{geometry_section, input_section, irradiance_section, profile_section};
pub(super) use style::CSS;
