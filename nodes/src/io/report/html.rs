//! The HTML building blocks of the report: escaping, numbers for people, base64 `data:`
//! URIs, figures and sections.

use std::fmt::Write as _;

/// Standard base64 with padding (RFC 4648), for the `data:` URIs.
pub(crate) fn base64(bytes: &[u8]) -> String {
    const TABLE: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for chunk in bytes.chunks(3) {
        let b = |i: usize| chunk.get(i).copied().unwrap_or(0) as u32;
        let n = (b(0) << 16) | (b(1) << 8) | b(2);
        for i in 0..4 {
            if i <= chunk.len() {
                out.push(TABLE[(n >> (18 - 6 * i) & 63) as usize] as char);
            } else {
                out.push('=');
            }
        }
    }
    out
}

/// Escape text for HTML element content and quoted attribute values.
pub(in crate::io) fn esc(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

/// A number for people: integers as such, else four significant digits, in exponent form
/// when tiny or huge (solver residuals are 1e-12, condition numbers 1e9).
pub(super) fn num(v: f64) -> String {
    if v == 0.0 || !v.is_finite() {
        return format!("{v}");
    }
    let a = v.abs();
    if v.fract() == 0.0 && a < 1e6 {
        return format!("{}", v as i64);
    }
    if (1e-3..1e5).contains(&a) {
        let digits = (3 - a.log10().floor() as i32).max(0) as usize;
        let s = format!("{v:.digits$}");
        return if s.contains('.') { s.trim_end_matches('0').trim_end_matches('.').to_string() } else { s };
    }
    let s = format!("{v:.3e}");
    let (mantissa, exp) = s.split_once('e').unwrap_or((&s, "0"));
    format!("{}e{exp}", mantissa.trim_end_matches('0').trim_end_matches('.'))
}

/// A record key for a table heading: escaped, with a break opportunity after each `_` and
/// at least every [`KEY_RUN`] characters, so `condition_number_preconditioned` wraps at its
/// words instead of letter by letter or widening the table.
pub(super) fn key_html(key: &str) -> String {
    let mut out = String::with_capacity(key.len() + 8);
    let mut run = 0;
    for c in key.chars() {
        out.push_str(&esc(c.encode_utf8(&mut [0; 4])));
        run += 1;
        if c == '_' || c == '-' || c == '.' || run >= KEY_RUN {
            out.push_str("<wbr>");
            run = 0;
        }
    }
    out
}

/// Longest run of a record key without a break opportunity.
const KEY_RUN: usize = 16;

pub(super) fn deg(radians: f64) -> String {
    format!("{:.0}°", radians.to_degrees())
}

pub(super) fn missing(what: &str) -> String {
    format!("<p class=\"missing\">{}: not connected</p>\n", esc(what))
}

pub(super) fn png_uri(png: &[u8]) -> String {
    format!("data:image/png;base64,{}", base64(png))
}

/// A figure of one picture; `class` sets its width in the grid (see the CSS).
pub(super) fn figure(uri: &str, alt: &str, caption: &str, class: &str) -> String {
    format!(
        "<figure class=\"{class}\"><img src=\"{uri}\" alt=\"{}\"><figcaption>{}</figcaption></figure>\n",
        esc(alt),
        esc(caption)
    )
}

pub(in crate::io) fn section(body: &mut String, id: &str, title: &str, intro: &str, content: &str) {
    let _ = write!(body, "<section id=\"{id}\">\n<h2>{}</h2>\n", esc(title));
    if !intro.is_empty() {
        let _ = writeln!(body, "<p class=\"intro\">{}</p>", esc(intro));
    }
    body.push_str(content);
    body.push_str("</section>\n");
}

/// Decodes [`base64`], for the tests that read the pictures back out of a page.
#[cfg(test)]
pub(in crate::io) fn decode_base64(s: &str) -> Vec<u8> {
    let value = |c: u8| match c {
        b'A'..=b'Z' => c - b'A',
        b'a'..=b'z' => c - b'a' + 26,
        b'0'..=b'9' => c - b'0' + 52,
        b'+' => 62,
        b'/' => 63,
        _ => panic!("not base64: {c}"),
    };
    let mut out = vec![];
    for chunk in s.as_bytes().chunks(4) {
        let pad = chunk.iter().filter(|c| **c == b'=').count();
        let n = chunk.iter().take(4 - pad).enumerate().fold(0u32, |n, (i, c)| n | (value(*c) as u32) << (18 - 6 * i));
        out.extend_from_slice(&[(n >> 16) as u8, (n >> 8) as u8, n as u8][..3 - pad]);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_matches_rfc_4648() {
        for (plain, coded) in
            [("", ""), ("f", "Zg=="), ("fo", "Zm8="), ("foo", "Zm9v"), ("foob", "Zm9vYg=="), ("foobar", "Zm9vYmFy")]
        {
            assert_eq!(base64(plain.as_bytes()), coded);
            assert_eq!(decode_base64(coded), plain.as_bytes());
        }
        let bytes: Vec<u8> = (0..=255).collect();
        assert_eq!(decode_base64(&base64(&bytes)), bytes);
    }

    #[test]
    fn numbers_stay_short() {
        assert_eq!(num(0.30000000000000004), "0.3");
        assert_eq!(num(31.0), "31");
        assert_eq!(num(3.2e-11), "3.2e-11");
        assert_eq!(num(123456.7), "1.235e5");
        assert_eq!(num(-0.0123456), "-0.01235");
    }
}
