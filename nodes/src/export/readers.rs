//! Readers of the exported files, for the tests: just enough of pbrt's scene syntax, XML,
//! Python literals and CSV to check the numbers a renderer would read, rather than substrings
//! of the text.

use std::collections::BTreeMap;

use serde_json::json;

pub(super) fn parse_numbers<'a>(words: impl IntoIterator<Item = &'a str>) -> Vec<f64> {
    words.into_iter().map(|w| w.trim().parse::<f64>().unwrap_or_else(|e| panic!("{w:?}: {e}"))).collect()
}

/// pbrt's scene syntax: `#` comments, quoted strings, `[ ]`, bare words. Returns the one
/// MakeNamedMaterial's name and its parameters as "type name" -> values.
pub(super) fn pbrt_material(text: &str) -> (String, BTreeMap<String, Vec<String>>) {
    let mut tokens = Vec::new();
    let mut chars = text.chars().peekable();
    while let Some(c) = chars.next() {
        match c {
            '#' => while chars.next_if(|&c| c != '\n').is_some() {},
            c if c.is_whitespace() => {}
            '"' => {
                let s: String = chars.by_ref().take_while(|&c| c != '"').collect();
                tokens.push(format!("\"{s}\""));
            }
            '[' | ']' => tokens.push(c.to_string()),
            c => {
                let mut w = c.to_string();
                while let Some(c) = chars.next_if(|c| !c.is_whitespace() && !"[]\"#".contains(*c)) {
                    w.push(c);
                }
                tokens.push(w);
            }
        }
    }
    let unquote = |t: &str| t.strip_prefix('"').and_then(|t| t.strip_suffix('"')).map(str::to_string);
    assert_eq!(tokens[0], "MakeNamedMaterial", "{tokens:?}");
    let name = unquote(&tokens[1]).unwrap();
    let mut params = BTreeMap::new();
    let mut rest = tokens[2..].iter();
    while let Some(decl) = rest.next() {
        let decl = unquote(decl).unwrap_or_else(|| panic!("expected a \"type name\", got {decl}"));
        assert_eq!(rest.next().map(String::as_str), Some("["), "{decl}");
        let values: Vec<String> =
            rest.by_ref().take_while(|t| *t != "]").map(|t| unquote(t).unwrap_or_else(|| t.clone())).collect();
        assert!(params.insert(decl.clone(), values).is_none(), "{decl} twice");
    }
    (name, params)
}

pub(super) struct Element {
    pub(super) tag: String,
    pub(super) attrs: BTreeMap<String, String>,
    pub(super) parent: Option<usize>,
}

/// Elements of a small XML document (no text content, no entities), checking nesting.
pub(super) fn xml_elements(text: &str) -> Vec<Element> {
    let mut elements: Vec<Element> = Vec::new();
    let mut open: Vec<usize> = Vec::new();
    let mut rest = text;
    while let Some(start) = rest.find('<') {
        assert!(rest[..start].trim().is_empty(), "text outside tags: {:?}", &rest[..start]);
        rest = &rest[start..];
        if let Some(comment) = rest.strip_prefix("<!--") {
            let end = comment.find("-->").expect("unclosed comment");
            rest = &comment[end + 3..];
            continue;
        }
        let end = rest.find('>').expect("unclosed tag");
        let tag = &rest[1..end];
        rest = &rest[end + 1..];
        if tag.starts_with('?') {
            continue;
        }
        if let Some(closing) = tag.strip_prefix('/') {
            let i = open.pop().expect("closing tag without opening");
            assert_eq!(elements[i].tag, closing.trim());
            continue;
        }
        let (body, self_closing) = match tag.strip_suffix('/') {
            Some(body) => (body, true),
            None => (tag, false),
        };
        let (name, mut attrs_text) = body.split_once(' ').unwrap_or((body, ""));
        let mut attrs = BTreeMap::new();
        while let Some((key, after)) = attrs_text.split_once("=\"") {
            let (value, after) = after.split_once('"').expect("unclosed attribute");
            assert!(attrs.insert(key.trim().to_string(), value.to_string()).is_none());
            attrs_text = after;
        }
        assert!(attrs_text.trim().is_empty(), "stray {attrs_text:?}");
        elements.push(Element { tag: name.to_string(), attrs, parent: open.last().copied() });
        if !self_closing {
            open.push(elements.len() - 1);
        }
    }
    assert!(rest.trim().is_empty() && open.is_empty(), "unclosed elements");
    elements
}

#[derive(Clone, Debug, PartialEq)]
enum Tok {
    Str(String),
    Num(f64),
    Ident(String),
    Punct(char),
    Eq,
    Newline,
}

/// Python tokens; newlines only outside brackets, where they end a statement.
fn python_tokens(text: &str) -> Vec<Tok> {
    let mut tokens = Vec::new();
    let mut depth = 0i32;
    let mut chars = text.chars().peekable();
    while let Some(c) = chars.next() {
        match c {
            '#' => while chars.next_if(|&c| c != '\n').is_some() {},
            '\n' if depth == 0 => tokens.push(Tok::Newline),
            c if c.is_whitespace() => {}
            '\'' | '"' => {
                let s: String = chars.by_ref().take_while(|&q| q != c).collect();
                assert!(!s.contains('\\'), "escapes are not expected: {s}");
                tokens.push(Tok::Str(s));
            }
            '0'..='9' | '-' => {
                let mut w = c.to_string();
                while let Some(c) = chars.next_if(|c| c.is_ascii_digit() || ".eE+-".contains(*c)) {
                    w.push(c);
                }
                tokens.push(Tok::Num(w.parse().unwrap_or_else(|e| panic!("{w}: {e}"))));
            }
            c if c.is_ascii_alphabetic() || c == '_' || c == '.' => {
                let mut w = c.to_string();
                while let Some(c) = chars.next_if(|c| c.is_ascii_alphanumeric() || *c == '_' || *c == '.') {
                    w.push(c);
                }
                tokens.push(Tok::Ident(w));
            }
            '=' => {
                if chars.next_if_eq(&'=').is_some() {
                    tokens.push(Tok::Ident("==".into()));
                } else {
                    tokens.push(Tok::Eq);
                }
            }
            '(' | '[' | '{' => {
                depth += 1;
                tokens.push(Tok::Punct(c));
            }
            ')' | ']' | '}' => {
                depth -= 1;
                tokens.push(Tok::Punct(c));
            }
            ':' | ',' => tokens.push(Tok::Punct(c)),
            c => panic!("unexpected character {c:?} in the Python export"),
        }
    }
    assert_eq!(depth, 0, "unbalanced brackets");
    tokens
}

/// A Python literal (str, float, True/False/None, dict, list, tuple as a list) from
/// `tokens`, with how many tokens it took.
fn python_literal(tokens: &[Tok]) -> Option<(serde_json::Value, usize)> {
    let close = |open| match open {
        '{' => '}',
        '[' => ']',
        _ => ')',
    };
    match tokens.first()? {
        Tok::Str(s) => Some((json!(s), 1)),
        Tok::Num(x) => Some((json!(x), 1)),
        Tok::Ident(w) => match w.as_str() {
            "True" => Some((json!(true), 1)),
            "False" => Some((json!(false), 1)),
            "None" => Some((serde_json::Value::Null, 1)),
            _ => None,
        },
        Tok::Punct(open @ ('{' | '[' | '(')) => {
            let end = close(*open);
            let (mut i, mut items, mut map) = (1, Vec::new(), serde_json::Map::new());
            loop {
                if tokens.get(i)? == &Tok::Punct(end) {
                    i += 1;
                    break;
                }
                if *open == '{' {
                    let Tok::Str(key) = tokens.get(i)? else { return None };
                    if tokens.get(i + 1)? != &Tok::Punct(':') {
                        return None;
                    }
                    let (value, n) = python_literal(&tokens[i + 2..])?;
                    map.insert(key.clone(), value);
                    i += 2 + n;
                } else {
                    let (value, n) = python_literal(&tokens[i..])?;
                    items.push(value);
                    i += n;
                }
                match tokens.get(i)? {
                    Tok::Punct(',') => i += 1,
                    t if *t == Tok::Punct(end) => {}
                    _ => return None,
                }
            }
            Some((if *open == '{' { serde_json::Value::Object(map) } else { json!(items) }, i))
        }
        _ => None,
    }
}

/// Every top-level `target = literal` statement of a Python file, by the target's text
/// (`bsdf.inputs["IOR"].default_value`); statements of other forms are left out.
pub(super) fn python_assignments(text: &str) -> BTreeMap<String, serde_json::Value> {
    let tokens = python_tokens(text);
    let mut out = BTreeMap::new();
    for statement in tokens.split(|t| *t == Tok::Newline) {
        let Some(eq) = statement.iter().position(|t| *t == Tok::Eq) else { continue };
        let target: String = statement[..eq]
            .iter()
            .map(|t| match t {
                Tok::Str(s) => format!("\"{s}\""),
                Tok::Ident(w) => w.clone(),
                Tok::Punct(c) => c.to_string(),
                t => panic!("{t:?} in an assignment target"),
            })
            .collect();
        if let Some((value, n)) = python_literal(&statement[eq + 1..]) {
            if n == statement.len() - eq - 1 {
                out.insert(target, value);
            }
        }
    }
    out
}

pub(super) fn json_numbers(v: &serde_json::Value) -> Vec<f64> {
    match v {
        serde_json::Value::Array(items) => items.iter().map(|x| x.as_f64().unwrap()).collect(),
        x => vec![x.as_f64().unwrap_or_else(|| panic!("{x} is not a number"))],
    }
}

/// CSV rows as numbers, after checking the header.
pub(super) fn csv_rows(text: &str) -> Vec<Vec<f64>> {
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("r_mm,R,G,B"));
    lines.map(|l| parse_numbers(l.split(','))).collect()
}
