//! Node kinds of the `io` stage: loaders of captures, images, mattes, depth and normal maps
//! and profiles; savers of profiles, records, images, captures and surfaces.
//!
//! - [`save_report`]: one self-contained HTML page (inlined PNGs, no script) with the inputs,
//!   geometry, lights, irradiance, the profile's plots and values, the solver's, fit's and
//!   export records, and renders of the profile on analytic spheres.
//!
//! The checks every loader applies (a path is given, a matte fits its image and is neither
//! empty nor everything, output names stay inside the output directory) live here, so
//! `load_capture` and the single-file loaders report the same problems the same way.

use std::path::{Path, PathBuf};

use bssrdf_api::{Mask, NodeError, Registry};

use crate::imageio::{self, MatteChannel};

pub mod load_capture;
pub mod load_depth;
pub mod load_image;
pub mod load_matte;
pub mod load_normals;
pub mod load_profile;
mod report;
pub mod save_capture;
pub mod save_image;
pub mod save_json;
pub mod save_lights;
pub mod save_profile;
pub mod save_report;
pub mod save_surface;

pub fn register(registry: &mut Registry) {
    registry.register(load_image::LoadImage);
    registry.register(load_matte::LoadMatte);
    registry.register(load_depth::LoadDepth);
    registry.register(load_normals::LoadNormals);
    registry.register(load_capture::LoadCapture);
    registry.register(save_profile::SaveProfile);
    registry.register(load_profile::LoadProfile);
    registry.register(save_json::SaveJson);
    registry.register(save_lights::SaveLights);
    registry.register(save_image::SaveImage);
    registry.register(save_capture::SaveCapture);
    registry.register(save_surface::SaveSurface);
    registry.register(save_report::SaveReport);
}

/// Decode parameters outside a run, with the same message as [`bssrdf_api::RunContext::params`].
pub(crate) fn decode<T: serde::de::DeserializeOwned>(params: &bssrdf_api::Params) -> Result<T, NodeError> {
    params.decode().map_err(|e| NodeError::new(format!("parameters: {e}")))
}

/// [`bssrdf_api::Node::output_files`] of a save kind: the names `names` gives for its
/// decoded parameters, none when they do not decode or check.
pub(crate) fn declared_files<T: serde::de::DeserializeOwned>(
    params: &bssrdf_api::Params,
    names: impl FnOnce(T) -> Result<Vec<String>, NodeError>,
) -> Vec<String> {
    decode::<T>(params).and_then(names).unwrap_or_default()
}

/// A path parameter that must be set.
pub(crate) fn required_path(param: &str, value: &str, what: &str) -> Result<PathBuf, NodeError> {
    if value.is_empty() {
        Err(NodeError::param(param, format!("no file given; set it to {what}")))
    } else {
        Ok(PathBuf::from(value))
    }
}

/// `value` as pretty-printed JSON with a final newline, the bytes of a `.json` output file;
/// `name` names the file in the error.
pub(crate) fn json_bytes(name: &str, value: &serde_json::Value) -> Result<Vec<u8>, NodeError> {
    let mut text =
        serde_json::to_string_pretty(value).map_err(|e| NodeError::new(format!("cannot encode {name}: {e}")))?;
    text.push('\n');
    Ok(text.into_bytes())
}

/// An output file name: relative, `/`-separated, without `..`, so that a save node can only
/// write under the run's output directory.
pub(crate) fn output_name(param: &str, name: &str) -> Result<String, NodeError> {
    let bad =
        |why: &str| Err(NodeError::param(param, format!("{name:?} {why}; use a relative name such as \"result\"")));
    if name.trim().is_empty() {
        return bad("is empty");
    }
    if name.starts_with('/') || name.contains('\\') || name.contains(':') {
        return bad("is not a relative `/`-separated path");
    }
    if name.split('/').any(|part| part.is_empty() || part == "." || part == "..") {
        return bad("has an empty, `.` or `..` component");
    }
    Ok(name.to_string())
}

/// `dir/file` for an output name that may itself contain folders.
pub(crate) fn sibling(name: &str, file: &str) -> String {
    match name.rsplit_once('/') {
        Some((dir, _)) => format!("{dir}/{file}"),
        None => file.to_string(),
    }
}

/// An error unless a file's grid is as large as the reference it must line up with.
pub(crate) fn check_size(
    path: &Path,
    what: &str,
    size: (usize, usize),
    reference: &str,
    reference_size: (usize, usize),
) -> Result<(), NodeError> {
    if size == reference_size {
        return Ok(());
    }
    Err(NodeError::new(format!(
        "{what} {} is {}x{} but {reference} is {}x{}: use the {what} made for this image, \
         or resample it to {}x{}",
        path.display(),
        size.0,
        size.1,
        reference_size.0,
        reference_size.1,
        reference_size.0,
        reference_size.1
    )))
}

/// Read a matte and check it: sized like the image it belongs to (when given, described by
/// `reference`), not empty, and not the whole image (then nothing is background, which is
/// nearly always an inverted matte or the wrong channel).
pub(crate) fn read_checked_matte(
    path: &Path,
    channel: MatteChannel,
    threshold: f32,
    image: Option<(&str, (usize, usize))>,
    budget: imageio::Budget,
) -> Result<Mask, NodeError> {
    let mask = imageio::read_mask_within(path, channel, threshold, budget)?;
    if let Some((reference, size)) = image {
        check_size(path, "matte", (mask.width, mask.height), reference, size)?;
    }
    let on = mask.data.iter().filter(|&&m| m).count();
    if on == 0 {
        return Err(NodeError::file(
            path,
            format!(
                "the matte is empty (no pixel above threshold {threshold}); the object must be white \
                 (or opaque in alpha): check the channel and threshold"
            ),
        ));
    }
    if on == mask.len() {
        return Err(NodeError::file(
            path,
            format!(
                "the matte covers the whole {}x{} image, so nothing is background; it is probably \
                 inverted (the object must be white, the background black) or the wrong channel",
                mask.width, mask.height
            ),
        ));
    }
    Ok(mask)
}

#[cfg(test)]
pub(crate) mod testutil {
    pub use crate::testing::{groundtruth, params, run, run_warned, string as s};

    use bssrdf_api::Grid;

    /// A disc matte of a w x h grid.
    pub fn disc(w: usize, h: usize) -> Grid<bool> {
        let data = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f64 + 0.5 - w as f64 / 2.0, (i / w) as f64 + 0.5 - h as f64 / 2.0);
                x * x + y * y < (w.min(h) as f64 * 0.4).powi(2)
            })
            .collect();
        Grid::from_vec(w, h, data)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn output_names_stay_inside() {
        assert_eq!(output_name("name", "a/b").unwrap(), "a/b");
        for bad in ["", "/abs", "../up", "a/../b", "a//b", "c:\\x", "a/"] {
            let err = output_name("name", bad).unwrap_err().message;
            assert!(err.contains("parameter `name`"), "{bad}: {err}");
        }
        assert_eq!(sibling("out/depth", "normals.png"), "out/normals.png");
        assert_eq!(sibling("depth", "normals.png"), "normals.png");
    }

    #[test]
    fn registry_holds_every_io_kind_with_docs() {
        let mut r = Registry::new();
        register(&mut r);
        let names: Vec<_> = r.names().collect();
        assert_eq!(names.len(), 13, "{names:?}");
        for node in r.kinds() {
            assert!(!node.doc().is_empty() && node.version() >= 1, "{}", node.kind());
            assert!(node.kind().chars().all(|c| c.is_ascii_lowercase() || c == '_'));
            // Defaults decode (or fail only for a missing required path).
            let params = testutil::params(node.as_ref(), &[]);
            if let Err(e) = node.check_params(&params) {
                assert!(e.message.contains("no file given"), "{}: {e}", node.kind());
            }
        }
    }
}
