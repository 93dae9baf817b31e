//! Reading and writing image files (EXR, Radiance RGBE, PNG, JPEG) and colour encodings.
//!
//! Every reader returns a [`NodeError`] naming the file and saying what to do; none panics
//! on a malformed file. Writers encode into memory, because save nodes hand the engine
//! [`bssrdf_api::Files`] rather than writing themselves.
//!
//! Grids are row-major with row 0 at the top, which is also the storage order of every
//! format here, so no flipping happens anywhere.

/// The version of image and matte reading and writing, tone mapping: composed into the version of every kind that runs this code;
/// bump it when a change here changes any result.
pub const VERSION: u32 = 1;

use std::io::{BufReader, Cursor};
use std::path::Path;

use bssrdf_api::{Grid, Image, Mask, NodeError, ScalarMap};
use image::{DynamicImage, ImageFormat};

/// The file formats an RGB image may be read from, by extension.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RgbFormat {
    Exr,
    Hdr,
    Png,
    Jpeg,
}

impl RgbFormat {
    /// The format implied by a file's extension (case-insensitive).
    pub fn from_path(path: &Path) -> Result<Self, NodeError> {
        let ext = path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase).unwrap_or_default();
        match ext.as_str() {
            "exr" => Ok(RgbFormat::Exr),
            "hdr" | "rgbe" | "pic" => Ok(RgbFormat::Hdr),
            "png" => Ok(RgbFormat::Png),
            "jpg" | "jpeg" => Ok(RgbFormat::Jpeg),
            _ => Err(NodeError::file(
                path,
                "unsupported image extension; use .exr (linear float), .hdr (Radiance RGBE), or .png/.jpg (8-bit sRGB)",
            )),
        }
    }

    /// Whether the format stores display-encoded 8-bit values rather than linear radiance.
    pub fn is_ldr(self) -> bool {
        matches!(self, RgbFormat::Png | RgbFormat::Jpeg)
    }

    fn image_format(self) -> ImageFormat {
        match self {
            RgbFormat::Exr => ImageFormat::OpenExr,
            RgbFormat::Hdr => ImageFormat::Hdr,
            RgbFormat::Png => ImageFormat::Png,
            RgbFormat::Jpeg => ImageFormat::Jpeg,
        }
    }
}

/// sRGB transfer function, encoded value in [0, 1] to linear.
pub fn srgb_to_linear(c: f32) -> f32 {
    if c <= 0.04045 {
        c / 12.92
    } else {
        ((c + 0.055) / 1.055).powf(2.4)
    }
}

/// Inverse sRGB transfer function, linear to encoded; input clamped to [0, 1].
pub fn linear_to_srgb(l: f32) -> f32 {
    let l = if l.is_nan() { 0.0 } else { l.clamp(0.0, 1.0) };
    if l <= 0.003_130_8 {
        12.92 * l
    } else {
        1.055 * l.powf(1.0 / 2.4) - 0.055
    }
}

/// A linear value to an 8-bit sRGB code.
pub fn linear_to_srgb8(l: f32) -> u8 {
    (linear_to_srgb(l) * 255.0 + 0.5) as u8
}

/// The default of the loaders' pixel budget (`max_megapixels`): 64 million pixels (an 8000 x
/// 8000 photo) take about 0.8 GB as linear RGB, and the estimate works on a downscaled copy
/// anyway. A larger header (a small file can claim any size) is an error before any pixel is
/// decoded.
pub const MAX_PIXELS: u64 = 64 << 20;

/// The most pixels a reader decodes from one file; checked against the file's header before
/// anything is allocated, and held to by the decoder.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Budget {
    pub pixels: u64,
}

impl Default for Budget {
    fn default() -> Self {
        Budget { pixels: MAX_PIXELS }
    }
}

impl Budget {
    /// The loaders' parameter of that name and its documentation.
    pub const PARAM: &'static str = "max_megapixels";
    /// The largest budget a loader takes: 4096 million pixels.
    pub const MAX_MEGAPIXELS: f64 = 4096.0;

    /// The loaders' parameter: their budget in million pixels.
    pub fn param() -> bssrdf_api::ParamSpec {
        bssrdf_api::ParamSpec::float(
            Self::PARAM,
            (MAX_PIXELS >> 20) as f64,
            "the most pixels (in millions) read from one file; a file whose header claims more is refused before \
             anything is decoded. Raise it for a larger photo if the machine has the memory",
        )
    }

    /// A budget of `megapixels` million pixels (2^20), checked as the parameter
    /// [`Budget::PARAM`].
    pub fn megapixels(megapixels: f64) -> Result<Budget, NodeError> {
        if !(1.0..=Self::MAX_MEGAPIXELS).contains(&megapixels) {
            return Err(NodeError::param(
                Self::PARAM,
                format!("must be between 1 and {} (million pixels), got {megapixels}", Self::MAX_MEGAPIXELS),
            ));
        }
        Ok(Budget { pixels: (megapixels * (1u64 << 20) as f64) as u64 })
    }

    /// An error unless a `width` x `height` image is within the budget.
    pub fn check(&self, path: &Path, width: u64, height: u64) -> Result<(), NodeError> {
        match width.checked_mul(height) {
            Some(n) if n <= self.pixels => Ok(()),
            _ => Err(NodeError::file(
                path,
                format!(
                    "its header says {width} x {height} pixels, more than the {} million this node reads (its \
                     parameter `{}`); raise that parameter if the machine has the memory (about 12 bytes a pixel), \
                     or downscale the image first: the estimate works at about 200 pixels across the object",
                    self.pixels as f64 / (1u64 << 20) as f64,
                    Self::PARAM
                ),
            )),
        }
    }

    /// Limits for `image`'s decoders: the budget's pixels in 16-bit RGBA, and some headroom.
    fn decode_limits(&self) -> image::Limits {
        let mut limits = image::Limits::default();
        limits.max_alloc = Some(self.pixels.saturating_mul(8).saturating_add(64 << 20));
        limits
    }
}

/// An error if `path` exists but is not a regular file (a FIFO, a socket, a device, a
/// folder): opening a FIFO waits for a writer, maybe for ever. A missing path is left to the
/// reader, whose message says so.
pub fn check_regular_file(path: &Path) -> Result<(), NodeError> {
    match std::fs::metadata(path) {
        Ok(meta) if !meta.is_file() => Err(NodeError::file(
            path,
            if meta.is_dir() {
                "is a folder, not a file".to_string()
            } else {
                "is not a regular file (a FIFO, a socket or a device), which this node does not read: reading it \
                 could wait for ever; give the path of a file"
                    .to_string()
            },
        )),
        _ => Ok(()),
    }
}

/// Decode an image file with `image`, reporting failures against the file. The size in the
/// header is checked first, and the decoder may allocate no more than that size implies.
fn decode(path: &Path, format: ImageFormat, budget: Budget) -> Result<DynamicImage, NodeError> {
    if format == ImageFormat::Hdr {
        return decode_hdr(path, budget);
    }
    let open = || {
        let file = std::fs::File::open(path).map_err(|e| NodeError::file(path, format!("cannot open: {e}")))?;
        Ok::<_, NodeError>(image::ImageReader::with_format(BufReader::new(file), format))
    };
    let (w, h) =
        open()?.into_dimensions().map_err(|e| NodeError::file(path, format!("cannot decode as {format:?}: {e}")))?;
    budget.check(path, w as u64, h as u64)?;
    let mut reader = open()?;
    reader.limits(budget.decode_limits());
    reader.decode().map_err(|e| NodeError::file(path, format!("cannot decode as {format:?}: {e}")))
}

/// Radiance files open with `#?` and the writing program's name (`#?RADIANCE`, `#?RGBE`,
/// ...), but `image` accepts only `#?RADIANCE`, so any other name is rewritten first.
fn decode_hdr(path: &Path, budget: Budget) -> Result<DynamicImage, NodeError> {
    let mut bytes = std::fs::read(path).map_err(|e| NodeError::file(path, format!("cannot open: {e}")))?;
    const SIGNATURE: &[u8] = b"#?RADIANCE";
    if bytes.starts_with(b"#?") && !bytes.starts_with(SIGNATURE) {
        let end = bytes.iter().position(|&b| b == b'\n').unwrap_or(bytes.len());
        bytes.splice(0..end, SIGNATURE.iter().copied());
    }
    let (w, h) = image::ImageReader::with_format(Cursor::new(&bytes), ImageFormat::Hdr)
        .into_dimensions()
        .map_err(|e| NodeError::file(path, format!("cannot decode as Radiance HDR: {e}")))?;
    budget.check(path, w as u64, h as u64)?;
    let mut reader = image::ImageReader::with_format(Cursor::new(bytes), ImageFormat::Hdr);
    reader.limits(budget.decode_limits());
    reader.decode().map_err(|e| NodeError::file(path, format!("cannot decode as Radiance HDR: {e}")))
}

/// Channel names of the first layer of an EXR file.
pub fn exr_channel_names(path: &Path) -> Result<Vec<String>, NodeError> {
    exr_channel_names_within(path, Budget::default())
}

/// [`exr_channel_names`], with every layer's size checked against `budget`.
pub fn exr_channel_names_within(path: &Path, budget: Budget) -> Result<Vec<String>, NodeError> {
    let meta = exr::meta::MetaData::read_from_file(path, false)
        .map_err(|e| NodeError::file(path, format!("not a readable OpenEXR file: {e}")))?;
    let header = meta.headers.first().ok_or_else(|| NodeError::file(path, "OpenEXR file has no layer"))?;
    for h in &meta.headers {
        let (display, data) = (h.shared_attributes.display_window.size, h.layer_size);
        budget.check(path, display.width() as u64, display.height() as u64)?;
        budget.check(path, data.width() as u64, data.height() as u64)?;
    }
    Ok(header.channels.list.iter().map(|c| c.name.to_string()).collect())
}

/// The warning for a photo read from an 8-bit file, `None` for a linear one. `what` names
/// where the file came from (`parameter `path`: the image`); nodes report it with
/// `RunContext::warn` after [`read_rgb`].
pub fn eight_bit_warning(path: &Path, what: &str) -> Option<String> {
    let format = RgbFormat::from_path(path).ok().filter(|f| f.is_ldr())?;
    let name = if format == RgbFormat::Png { "PNG" } else { "JPEG" };
    Some(format!(
        "{what} {} is an 8-bit {name} file, decoded from sRGB: its highlights are clipped and the \
         faint tails the profile is estimated from are quantised, which biases the estimate. \
         Prefer an .exr or .hdr capture of the same scene.",
        path.display()
    ))
}

/// Read a linear RGB image; the format follows the extension.
///
/// EXR and HDR are taken as linear radiance. PNG and JPEG are decoded from sRGB to linear;
/// 8-bit input clips highlights and quantises the faint tails of the profile, which a node
/// reading a photo reports with [`eight_bit_warning`]. Alpha is ignored. Non-finite pixels
/// are an error.
pub fn read_rgb(path: &Path) -> Result<Image, NodeError> {
    read_rgb_within(path, Budget::default())
}

/// [`read_rgb`] of a file within `budget`.
pub fn read_rgb_within(path: &Path, budget: Budget) -> Result<Image, NodeError> {
    check_regular_file(path)?;
    let format = RgbFormat::from_path(path)?;
    if format == RgbFormat::Exr {
        let names = exr_channel_names_within(path, budget)?;
        let missing: Vec<&str> = ["R", "G", "B"].into_iter().filter(|c| !names.iter().any(|n| n == c)).collect();
        if !missing.is_empty() {
            return Err(NodeError::file(
                path,
                format!(
                    "OpenEXR file has channels [{}] but an RGB image needs R, G and B (missing {}); \
                     a single-channel EXR is a depth map, load it with load_depth",
                    names.join(", "),
                    missing.join(", ")
                ),
            ));
        }
    }
    let decoded = decode(path, format.image_format(), budget)?;
    // Converted in place where the decoder already gave f32 RGB (EXR, HDR), and the decoded
    // copy dropped as soon as it is converted: at most two full-size copies at once.
    let rgb = decoded.into_rgb32f();
    let (width, height) = (rgb.width() as usize, rgb.height() as usize);
    let raw = rgb.into_raw();
    let mut data: Vec<[f32; 3]> = raw.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect();
    drop(raw);
    if format.is_ldr() {
        for p in &mut data {
            *p = p.map(srgb_to_linear);
        }
    }
    check_finite(path, width, data.iter().map(|p| p.iter().all(|c| c.is_finite())))?;
    Ok(Grid::from_vec(width, height, data))
}

/// Largest radiance accepted in a photo: far above any physical scene in any unit
/// (sunlight is about 1e7 W sr^-1 m^-2), far enough below f32's range that the estimator's
/// squared sums of radiance stay finite.
pub const MAX_RADIANCE: f32 = 1e12;

/// [`read_rgb`] for a photo of radiance: an error if any value exceeds [`MAX_RADIANCE`] or
/// no value is positive; negative values (a denoiser's or a background subtraction's
/// undershoot) are set to 0, with a warning that says how many and how negative.
pub fn read_radiance(path: &Path, budget: Budget) -> Result<(Image, Option<String>), NodeError> {
    let mut image = read_rgb_within(path, budget)?;
    let (mut peak, mut lowest, mut negative) = (0f32, 0f32, 0usize);
    for &v in image.data.iter().flatten() {
        peak = peak.max(v);
        lowest = lowest.min(v);
        negative += usize::from(v < 0.0);
    }
    if peak > MAX_RADIANCE {
        return Err(NodeError::file(
            path,
            format!(
                "has radiance up to {peak:.3e}, above the {MAX_RADIANCE:.0e} the estimator's sums hold; \
                 scale the image to a sensible exposure first"
            ),
        ));
    }
    if peak <= 0.0 {
        return Err(NodeError::file(
            path,
            "has no positive radiance (every value is zero or negative): there is no shading to estimate from; \
             check that it is the right file and its exposure",
        ));
    }
    if negative > 0 {
        for v in image.data.iter_mut().flatten() {
            *v = v.max(0.0);
        }
    }
    let warning = (negative > 0).then(|| {
        format!(
            "{}: {negative} channel value{} negative (down to {lowest:.3e}, against a brightest value of \
             {peak:.3e}); radiance cannot be, so they are read as 0. Check how the file was made if that is many",
            path.display(),
            if negative == 1 { " is" } else { "s are" },
        )
    });
    Ok((image, warning))
}

/// An error naming the file, the count and the first (row, col) of non-finite pixels.
pub fn check_finite(path: &Path, width: usize, finite: impl Iterator<Item = bool>) -> Result<(), NodeError> {
    let mut count = 0usize;
    let mut first = None;
    for (i, ok) in finite.enumerate() {
        if !ok {
            count += 1;
            first.get_or_insert(i);
        }
    }
    match first {
        None => Ok(()),
        Some(i) => Err(NodeError::file(
            path,
            format!(
                "{count} pixel{} NaN or infinite, the first at (row {}, col {}); \
                 repair or re-render the file (e.g. replace them by the median of their neighbours)",
                if count == 1 { " is" } else { "s are" },
                i / width.max(1),
                i % width.max(1)
            ),
        )),
    }
}

/// Which channel of a matte file holds coverage.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MatteChannel {
    /// Alpha when the file has a non-constant alpha channel, gray otherwise.
    Auto,
    /// The mean of R, G and B.
    Gray,
    /// The alpha channel.
    Alpha,
}

/// Read a matte: a pixel is in the mask when its coverage exceeds `threshold`.
///
/// Coverage is the stored value normalised to [0, 1] with no transfer function: mattes
/// hold fractions, not colours.
pub fn read_mask(path: &Path, channel: MatteChannel, threshold: f32) -> Result<Mask, NodeError> {
    read_mask_within(path, channel, threshold, Budget::default())
}

/// [`read_mask`] of a file within `budget`.
pub fn read_mask_within(path: &Path, channel: MatteChannel, threshold: f32, budget: Budget) -> Result<Mask, NodeError> {
    check_regular_file(path)?;
    let format = RgbFormat::from_path(path)?;
    let decoded = decode(path, format.image_format(), budget)?;
    let rgba = decoded.to_rgba32f();
    let (width, height) = (rgba.width() as usize, rgba.height() as usize);
    let has_alpha = decoded.color().has_alpha();
    let alpha_varies = has_alpha && {
        let first = rgba.pixels().next().map(|p| p.0[3]);
        rgba.pixels().any(|p| Some(p.0[3]) != first)
    };
    let use_alpha = match channel {
        MatteChannel::Auto => alpha_varies,
        MatteChannel::Gray => false,
        MatteChannel::Alpha => {
            if !has_alpha {
                return Err(NodeError::file(
                    path,
                    "the matte has no alpha channel; use channel \"gray\" (or \"auto\") for a gray matte",
                ));
            }
            true
        }
    };
    let data = rgba
        .pixels()
        .map(|p| {
            let v = if use_alpha { p.0[3] } else { (p.0[0] + p.0[1] + p.0[2]) / 3.0 };
            v > threshold
        })
        .collect();
    Ok(Grid::from_vec(width, height, data))
}

/// Read a single-channel EXR (any channel name, e.g. `Y` or `Z`) with the `exr` crate, since
/// `image` only reads RGB(A) EXR. The data window is placed in the display window, as
/// `image` does for RGB files, so depth and colour grids of one capture line up.
pub fn read_single_channel_exr(path: &Path) -> Result<ScalarMap, NodeError> {
    read_single_channel_exr_within(path, Budget::default())
}

/// [`read_single_channel_exr`] of a file within `budget`.
pub fn read_single_channel_exr_within(path: &Path, budget: Budget) -> Result<ScalarMap, NodeError> {
    let mut exr = read_exr_channels_within(path, budget)?;
    if exr.channels.len() != 1 {
        let names: Vec<&str> = exr.channels.keys().map(String::as_str).collect();
        return Err(NodeError::file(
            path,
            format!(
                "expected a single-channel OpenEXR file (one channel such as Y or Z), found channels [{}]",
                names.join(", ")
            ),
        ));
    }
    let (_, data) = exr.channels.pop_first().expect("one channel");
    check_finite(path, exr.width, data.iter().map(|v| v.is_finite()))?;
    Ok(Grid::from_vec(exr.width, exr.height, data))
}

/// The float channels of an OpenEXR file's first layer by name, each `width * height`
/// values in the display window, and the layer's other header attributes.
pub struct ExrChannels {
    pub width: usize,
    pub height: usize,
    pub channels: std::collections::BTreeMap<String, Vec<f32>>,
    pub attributes: std::collections::HashMap<String, exr::meta::attribute::AttributeValue>,
}

impl ExrChannels {
    /// A number attribute (written as a float or a double).
    pub fn number(&self, name: &str) -> Option<f64> {
        use exr::meta::attribute::AttributeValue as A;
        match self.attributes.get(name)? {
            A::F64(v) => Some(*v),
            A::F32(v) => Some(*v as f64),
            A::I32(v) => Some(*v as f64),
            _ => None,
        }
    }

    /// A text attribute.
    pub fn text(&self, name: &str) -> Option<String> {
        match self.attributes.get(name)? {
            exr::meta::attribute::AttributeValue::Text(t) => Some(t.to_string()),
            _ => None,
        }
    }
}

/// Read every channel of an OpenEXR file's first layer with the `exr` crate, since `image`
/// only reads RGB(A). The data window is placed in the display window, as `image` does for
/// RGB files, so depth and colour grids of one capture line up; pixels outside the data
/// window are 0.
pub fn read_exr_channels_within(path: &Path, budget: Budget) -> Result<ExrChannels, NodeError> {
    check_regular_file(path)?;
    exr_channel_names_within(path, budget)?;
    let img = exr::prelude::read_first_flat_layer_from_file(path)
        .map_err(|e| NodeError::file(path, format!("not a readable OpenEXR file: {e}")))?;
    let layer = &img.layer_data;
    let display = img.attributes.display_window;
    let (width, height) = (display.size.width(), display.size.height());
    let offset_x = layer.attributes.layer_position.x() as i64 - display.position.x() as i64;
    let offset_y = layer.attributes.layer_position.y() as i64 - display.position.y() as i64;
    let (lw, lh) = (layer.size.width(), layer.size.height());
    let mut channels = std::collections::BTreeMap::new();
    for channel in &layer.channel_data.list {
        let samples = &channel.sample_data;
        if samples.len() != lw * lh {
            return Err(NodeError::file(path, "subsampled OpenEXR channels are not supported; write full resolution"));
        }
        let mut data = vec![0.0f32; width * height];
        for (i, v) in samples.values_as_f32().enumerate() {
            let (x, y) = ((i % lw) as i64 + offset_x, (i / lw) as i64 + offset_y);
            if (0..width as i64).contains(&x) && (0..height as i64).contains(&y) {
                data[y as usize * width + x as usize] = v;
            }
        }
        channels.insert(channel.name.to_string(), data);
    }
    let attributes = layer.attributes.other.iter().map(|(k, v)| (k.to_string(), v.clone())).collect();
    Ok(ExrChannels { width, height, channels, attributes })
}

/// Encode float channels (each `width * height` values, row-major) as an OpenEXR file.
fn encode_exr_channels(width: usize, height: usize, channels: Vec<(&str, Vec<f32>)>) -> Result<Vec<u8>, NodeError> {
    encode_exr_with(width, height, channels, Vec::new())
}

/// [`encode_exr_channels`] with header attributes beside the channels.
pub fn encode_exr_with(
    width: usize,
    height: usize,
    channels: Vec<(&str, Vec<f32>)>,
    attributes: Vec<(&str, exr::meta::attribute::AttributeValue)>,
) -> Result<Vec<u8>, NodeError> {
    use exr::prelude::*;
    let list: Vec<AnyChannel<FlatSamples>> =
        channels.into_iter().map(|(name, values)| AnyChannel::new(name, FlatSamples::F32(values))).collect();
    let mut layer_attributes = LayerAttributes::default();
    for (name, value) in attributes {
        layer_attributes.other.insert(Text::from(name), value);
    }
    let layer = Layer::new((width, height), layer_attributes, Encoding::SMALL_LOSSLESS, AnyChannels::sort(list.into()));
    let mut bytes = Vec::new();
    Image::from_layer(layer)
        .write()
        .to_buffered(Cursor::new(&mut bytes))
        .map_err(|e| NodeError::new(format!("cannot encode OpenEXR: {e}")))?;
    Ok(bytes)
}

/// Encode a linear RGB image as a 32-bit float OpenEXR file with channels R, G, B.
pub fn encode_rgb_exr(image: &Grid<[f32; 3]>) -> Result<Vec<u8>, NodeError> {
    let channel = |c: usize| image.data.iter().map(|p| p[c]).collect::<Vec<f32>>();
    encode_exr_channels(image.width, image.height, vec![("R", channel(0)), ("G", channel(1)), ("B", channel(2))])
}

/// Encode a scalar map as a 32-bit float OpenEXR file with one channel `name`.
pub fn encode_scalar_exr(map: &ScalarMap, name: &str) -> Result<Vec<u8>, NodeError> {
    encode_exr_channels(map.width, map.height, vec![(name, map.data.clone())])
}

fn encode_png(
    width: usize,
    height: usize,
    bytes: &[u8],
    color: image::ExtendedColorType,
) -> Result<Vec<u8>, NodeError> {
    use image::ImageEncoder;
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new(&mut out)
        .write_image(bytes, width as u32, height as u32, color)
        .map_err(|e| NodeError::new(format!("cannot encode PNG: {e}")))?;
    Ok(out)
}

/// Encode 8-bit RGB pixels (row-major, 3 bytes each) as PNG.
pub fn encode_png_rgb8(width: usize, height: usize, rgb: &[u8]) -> Result<Vec<u8>, NodeError> {
    encode_png(width, height, rgb, image::ExtendedColorType::Rgb8)
}

/// Encode 8-bit gray pixels (row-major) as PNG.
pub fn encode_png_gray8(width: usize, height: usize, gray: &[u8]) -> Result<Vec<u8>, NodeError> {
    encode_png(width, height, gray, image::ExtendedColorType::L8)
}

/// A mask as an 8-bit gray PNG: 255 on, 0 off (the ground-truth matte convention).
pub fn encode_mask_png(mask: &Mask) -> Result<Vec<u8>, NodeError> {
    let gray: Vec<u8> = mask.data.iter().map(|&m| if m { 255 } else { 0 }).collect();
    encode_png_gray8(mask.width, mask.height, &gray)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A PNG that is only a header claiming `w` x `h` gray pixels: a small file can say any size.
    fn png_header_only(w: u32, h: u32) -> Vec<u8> {
        fn crc32(bytes: &[u8]) -> u32 {
            let mut c = 0xFFFF_FFFFu32;
            for &b in bytes {
                c ^= b as u32;
                for _ in 0..8 {
                    c = if c & 1 == 1 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
                }
            }
            !c
        }
        let mut ihdr = b"IHDR".to_vec();
        ihdr.extend_from_slice(&w.to_be_bytes());
        ihdr.extend_from_slice(&h.to_be_bytes());
        ihdr.extend_from_slice(&[8, 0, 0, 0, 0]);
        let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
        // The header, then an empty data chunk and the end: the decoder reads up to the data.
        for chunk in [ihdr, b"IDAT".to_vec(), b"IEND".to_vec()] {
            png.extend_from_slice(&(chunk.len() as u32 - 4).to_be_bytes());
            png.extend_from_slice(&chunk);
            png.extend_from_slice(&crc32(&chunk).to_be_bytes());
        }
        png
    }

    #[test]
    fn an_image_whose_header_claims_too_many_pixels_is_refused_before_decoding() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("huge.png");
        std::fs::write(&path, png_header_only(16384, 16384)).unwrap();
        for err in [read_rgb(&path).unwrap_err(), read_mask(&path, MatteChannel::Auto, 0.5).unwrap_err()] {
            assert!(err.message.contains("16384 x 16384") && err.message.contains("64 million"), "{}", err.message);
            assert!(err.message.contains("parameter `max_megapixels`"), "{}", err.message);
        }
        // A small claimed size gets as far as the missing pixel data.
        std::fs::write(&path, png_header_only(64, 64)).unwrap();
        let err = read_rgb(&path).unwrap_err().message;
        assert!(err.contains("cannot decode"), "{err}");
        // The budget is the loaders' parameter: 1.1 million pixels are refused under one million
        // and read (here: as far as the missing pixel data) under two.
        std::fs::write(&path, png_header_only(1100, 1000)).unwrap();
        let small = Budget::megapixels(1.0).unwrap();
        assert!(read_rgb_within(&path, small).unwrap_err().message.contains("more than the 1 million"));
        let err = read_rgb_within(&path, Budget::megapixels(2.0).unwrap()).unwrap_err().message;
        assert!(err.contains("cannot decode"), "{err}");
        for bad in [0.5, f64::NAN, 1e9] {
            assert!(Budget::megapixels(bad).unwrap_err().message.contains("max_megapixels"));
        }
    }

    fn groundtruth(case: &str) -> Option<std::path::PathBuf> {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/groundtruth").join(case);
        if dir.is_dir() {
            Some(dir)
        } else {
            println!("skipping: {} is missing", dir.display());
            None
        }
    }

    #[test]
    fn srgb_decode_known_values() {
        assert_eq!(srgb_to_linear(0.0), 0.0);
        assert!((srgb_to_linear(1.0) - 1.0).abs() < 1e-6);
        // 0.5 encoded is about 21.4% linear; the linear segment ends at 0.04045.
        assert!((srgb_to_linear(0.5) - 0.214_041).abs() < 1e-5);
        assert!((srgb_to_linear(0.04) - 0.04 / 12.92).abs() < 1e-7);
        assert!((srgb_to_linear(128.0 / 255.0) - 0.215_861).abs() < 1e-5);
    }

    #[test]
    fn srgb_round_trip_every_code() {
        for code in 0..=255u8 {
            let l = srgb_to_linear(code as f32 / 255.0);
            assert_eq!(linear_to_srgb8(l), code);
        }
        assert_eq!(linear_to_srgb8(f32::NAN), 0);
        assert_eq!(linear_to_srgb8(7.0), 255);
    }

    #[test]
    fn rgb_exr_round_trip_in_memory() {
        let dir = tempfile::tempdir().unwrap();
        let img = Grid::from_vec(3, 2, (0..6).map(|i| [i as f32, i as f32 * 0.5, -1.0e-3 * i as f32]).collect());
        let path = dir.path().join("x.exr");
        std::fs::write(&path, encode_rgb_exr(&img).unwrap()).unwrap();
        assert_eq!(read_rgb(&path).unwrap(), img);
    }

    #[test]
    fn scalar_exr_round_trip_any_channel_name() {
        let dir = tempfile::tempdir().unwrap();
        let map = Grid::from_vec(4, 3, (0..12).map(|i| i as f32 * 0.25 - 1.0).collect());
        for name in ["Y", "Z"] {
            let path = dir.path().join(format!("{name}.exr"));
            std::fs::write(&path, encode_scalar_exr(&map, name).unwrap()).unwrap();
            assert_eq!(exr_channel_names(&path).unwrap(), vec![name.to_string()]);
            assert_eq!(read_single_channel_exr(&path).unwrap(), map);
        }
    }

    #[test]
    fn single_channel_exr_as_rgb_is_a_clear_error() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("depth.exr");
        std::fs::write(&path, encode_scalar_exr(&Grid::filled(2, 2, 1.0), "Y").unwrap()).unwrap();
        let err = read_rgb(&path).unwrap_err().message;
        assert!(err.contains("depth.exr") && err.contains("[Y]") && err.contains("load_depth"), "{err}");
    }

    #[test]
    fn rgb_exr_as_single_channel_is_a_clear_error() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("rgb.exr");
        std::fs::write(&path, encode_rgb_exr(&Grid::filled(2, 2, [1.0; 3])).unwrap()).unwrap();
        let err = read_single_channel_exr(&path).unwrap_err().message;
        assert!(err.contains("rgb.exr") && err.contains("B, G, R"), "{err}");
    }

    #[test]
    fn png_is_decoded_from_srgb() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.png");
        std::fs::write(&path, encode_png_rgb8(2, 1, &[0, 128, 255, 10, 20, 30]).unwrap()).unwrap();
        let img = read_rgb(&path).unwrap();
        assert_eq!(img.width, 2);
        assert!((img.data[0][1] - srgb_to_linear(128.0 / 255.0)).abs() < 1e-6);
        assert!((img.data[0][2] - 1.0).abs() < 1e-6);
        assert!((img.data[1][0] - srgb_to_linear(10.0 / 255.0)).abs() < 1e-6);
    }

    #[test]
    fn nan_pixels_are_reported_with_count_and_position() {
        let dir = tempfile::tempdir().unwrap();
        let mut img = Grid::filled(5, 4, [0.5f32; 3]);
        img.data[2 * 5 + 3][1] = f32::NAN;
        img.data[3 * 5 + 1][0] = f32::INFINITY;
        let path = dir.path().join("bad.exr");
        std::fs::write(&path, encode_rgb_exr(&img).unwrap()).unwrap();
        let err = read_rgb(&path).unwrap_err().message;
        assert!(err.contains("bad.exr") && err.contains("2 pixels") && err.contains("(row 2, col 3)"), "{err}");
    }

    #[test]
    fn unknown_extension_and_missing_file_name_the_file() {
        let err = read_rgb(Path::new("/nonexistent/x.tiff")).unwrap_err().message;
        assert!(err.contains("x.tiff") && err.contains(".exr"), "{err}");
        let err = read_rgb(Path::new("/nonexistent/y.png")).unwrap_err().message;
        assert!(err.contains("y.png") && err.contains("cannot open"), "{err}");
        let err = read_single_channel_exr(Path::new("/nonexistent/z.exr")).unwrap_err().message;
        assert!(err.contains("z.exr"), "{err}");
    }

    #[test]
    fn corrupt_files_are_errors_not_panics() {
        let dir = tempfile::tempdir().unwrap();
        for name in ["c.exr", "c.hdr", "c.png", "c.jpg"] {
            let path = dir.path().join(name);
            std::fs::write(&path, b"not an image at all").unwrap();
            let err = read_rgb(&path).unwrap_err().message;
            assert!(err.contains(name), "{err}");
        }
        let path = dir.path().join("c.exr");
        assert!(read_single_channel_exr(&path).unwrap_err().message.contains("c.exr"));
    }

    #[test]
    fn mask_channels() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.png");
        // Gray says on/off/on/off, alpha says off/on/on/off: the channel choice decides.
        let rgba: Vec<u8> =
            [[255, 0], [0, 255], [255, 255], [0, 0]].iter().flat_map(|[g, a]| [*g, *g, *g, *a]).collect();
        image::RgbaImage::from_raw(4, 1, rgba).unwrap().save(&path).unwrap();
        let gray = read_mask(&path, MatteChannel::Gray, 0.5).unwrap();
        let alpha = read_mask(&path, MatteChannel::Alpha, 0.5).unwrap();
        let auto = read_mask(&path, MatteChannel::Auto, 0.5).unwrap();
        assert_eq!(gray.data, vec![true, false, true, false]);
        assert_eq!(alpha.data, vec![false, true, true, false]);
        assert_eq!(auto, alpha);

        let opaque = dir.path().join("o.png");
        std::fs::write(&opaque, encode_png_gray8(2, 1, &[200, 100]).unwrap()).unwrap();
        assert_eq!(read_mask(&opaque, MatteChannel::Auto, 0.5).unwrap().data, vec![true, false]);
        let err = read_mask(&opaque, MatteChannel::Alpha, 0.5).unwrap_err().message;
        assert!(err.contains("o.png") && err.contains("no alpha"), "{err}");
    }

    #[test]
    fn mask_png_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let mask = Grid::from_vec(3, 2, vec![true, false, false, true, true, false]);
        let path = dir.path().join("m.png");
        std::fs::write(&path, encode_mask_png(&mask).unwrap()).unwrap();
        assert_eq!(read_mask(&path, MatteChannel::Auto, 0.5).unwrap(), mask);
    }

    #[test]
    fn groundtruth_exr_and_hdr_agree() {
        let Some(dir) = groundtruth("apple-sphere-key") else { return };
        let exr = read_rgb(&dir.join("image.exr")).unwrap();
        let hdr = read_rgb(&dir.join("image.hdr")).unwrap();
        assert_eq!((exr.width, exr.height), (200, 200));
        assert!(exr.same_size(&hdr));
        // RGBE keeps 8 mantissa bits: agreement to about 1% of the pixel's largest channel.
        for (a, b) in exr.data.iter().zip(&hdr.data) {
            let scale = a.iter().fold(0.0f32, |m, v| m.max(*v));
            for c in 0..3 {
                assert!((a[c] - b[c]).abs() <= 0.01 * scale + 1e-6, "{a:?} vs {b:?}");
            }
        }
        let depth = read_single_channel_exr(&dir.join("depth.exr")).unwrap();
        assert!(depth.same_size(&exr));
        // The sphere of radius 10 mm: depth at the centre pixels is close to 10.
        assert!((depth.at(100, 100) - 10.0).abs() < 0.1, "{}", depth.at(100, 100));
        let mask = read_mask(&dir.join("matte.png"), MatteChannel::Auto, 0.5).unwrap();
        assert!(mask.same_size(&exr) && *mask.at(100, 100) && !*mask.at(0, 0));
    }
}
