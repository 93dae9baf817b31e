//! Node parameters: declarations with types, defaults and docs, and the merged map a node
//! decodes into its own typed struct.
//!
//! The engine merges a graph's parameters over the declared defaults, checks each given
//! value against its [`ParamType`], and hands the node a complete [`Params`]. A node decodes
//! it with [`Params::decode`] into a `#[derive(Deserialize)]` struct whose field names are
//! the parameter names.

use std::collections::BTreeMap;
use std::path::PathBuf;

use serde::de::DeserializeOwned;

/// The type of a parameter, as a user writes it in RON.
#[derive(Clone, Debug, PartialEq)]
pub enum ParamType {
    Bool,
    Int,
    Float,
    String,
    /// A file or directory. Its *contents* enter the cache key, not its name; a relative
    /// path is resolved against the graph file's folder (or the working directory for
    /// `--set`) before the node sees it. The empty string means "none".
    Path,
    /// A folder of which the node reads only the files named (relative to it): those files'
    /// contents enter the key, so anything else in the folder (notes, other renders) changes
    /// nothing. Resolved like [`ParamType::Path`].
    Folder(&'static [&'static str]),
    /// One of a fixed set of strings.
    Choice(&'static [&'static str]),
    /// Three numbers, written `(x, y, z)`.
    Vec3,
    /// A list of numbers, written `[a, b, ...]`.
    FloatList,
    /// A list of strings, written `["a", "b", ...]`.
    StringList,
    /// A list of files, written `["a", "b", ...]`: each resolved and hashed by contents as a
    /// [`ParamType::Path`] is.
    PathList,
}

impl ParamType {
    pub fn describe(&self) -> String {
        match self {
            ParamType::Bool => "bool".into(),
            ParamType::Int => "int".into(),
            ParamType::Float => "float".into(),
            ParamType::String => "string".into(),
            ParamType::Path => "path".into(),
            ParamType::Folder(_) => "folder".into(),
            ParamType::Choice(options) => {
                format!("one of {}", options.iter().map(|o| format!("\"{o}\"")).collect::<Vec<_>>().join(", "))
            }
            ParamType::Vec3 => "(x, y, z)".into(),
            ParamType::FloatList => "[float, ...]".into(),
            ParamType::StringList => "[string, ...]".into(),
            ParamType::PathList => "[path, ...]".into(),
        }
    }

    /// What a value of this type is, with its article, for messages: "an int", "a path",
    /// "one of \"a\", \"b\"".
    pub fn expected(&self) -> String {
        match self {
            ParamType::Bool => "a bool (true or false)".into(),
            ParamType::Int => "an int".into(),
            ParamType::Float => "a float".into(),
            ParamType::String => "a string".into(),
            ParamType::Path => "a path".into(),
            ParamType::Folder(_) => "a folder".into(),
            ParamType::Choice(_) => self.describe(),
            ParamType::Vec3 => "three numbers (x, y, z)".into(),
            ParamType::FloatList => "a list of numbers [a, b, ...]".into(),
            ParamType::StringList => "a list of strings [\"a\", \"b\", ...]".into(),
            ParamType::PathList => "a list of paths [\"a\", \"b\", ...]".into(),
        }
    }

    /// Whether a value of this type is text: strings, paths, folders and choices.
    pub fn is_text(&self) -> bool {
        matches!(self, ParamType::String | ParamType::Path | ParamType::Folder(_) | ParamType::Choice(_))
    }

    /// Check a value as a user typed it on the command line (`--set NODE.PARAM=TEXT`): RON,
    /// or, for a text type, plain text taken as the string. The error quotes the text.
    pub fn check_text(&self, text: &str) -> Result<ron::Value, String> {
        let as_ron = ron::from_str::<ron::Value>(text).ok().and_then(|v| self.check(&v).ok());
        let as_string = || self.is_text().then(|| self.check(&ron::Value::String(text.to_string())).ok()).flatten();
        as_ron.or_else(as_string).ok_or_else(|| format!("expected {}, got `{text}`", self.expected()))
    }

    /// Check a value against this type, and normalise it (ints given for floats become
    /// floats). The error says what was expected.
    pub fn check(&self, value: &ron::Value) -> Result<ron::Value, String> {
        use ron::Value as V;
        let number = |v: &V| match v {
            V::Number(n) => Some(n.into_f64()),
            _ => None,
        };
        let is_int =
            |v: &V| matches!(v, V::Number(n) if !matches!(n, ron::value::Number::F32(_) | ron::value::Number::F64(_)));
        let wrong = || format!("expected {}, found {}", self.expected(), describe_value(value));
        match self {
            ParamType::Bool => matches!(value, V::Bool(_)).then(|| value.clone()).ok_or_else(wrong),
            ParamType::Int => is_int(value).then(|| value.clone()).ok_or_else(wrong),
            ParamType::Float => number(value).map(|x| V::Number(ron::value::Number::from(x))).ok_or_else(wrong),
            ParamType::String | ParamType::Path | ParamType::Folder(_) => {
                matches!(value, V::String(_)).then(|| value.clone()).ok_or_else(wrong)
            }
            ParamType::Choice(options) => match value {
                V::String(s) if options.contains(&s.as_str()) => Ok(value.clone()),
                _ => Err(wrong()),
            },
            ParamType::Vec3 => match value {
                V::Seq(items) if items.len() == 3 && items.iter().all(|v| number(v).is_some()) => {
                    Ok(V::Seq(items.iter().map(|v| V::Number(number(v).unwrap().into())).collect()))
                }
                _ => Err(wrong()),
            },
            ParamType::FloatList => match value {
                V::Seq(items) if items.iter().all(|v| number(v).is_some()) => {
                    Ok(V::Seq(items.iter().map(|v| V::Number(number(v).unwrap().into())).collect()))
                }
                _ => Err(wrong()),
            },
            ParamType::StringList | ParamType::PathList => match value {
                V::Seq(items) if items.iter().all(|v| matches!(v, V::String(_))) => Ok(value.clone()),
                _ => Err(wrong()),
            },
        }
    }
}

/// A short description of a RON value for error messages.
pub fn describe_value(value: &ron::Value) -> String {
    use ron::Value as V;
    match value {
        V::Bool(b) => format!("bool {b}"),
        V::Char(c) => format!("char {c:?}"),
        V::Map(_) => "a map".into(),
        V::Number(n) => format!("number {}", n.into_f64()),
        V::Option(_) => "an option".into(),
        V::String(s) => format!("string {s:?}"),
        V::Bytes(_) => "bytes".into(),
        V::Seq(s) => format!("a list of {}", s.len()),
        V::Unit => "()".into(),
    }
}

/// Declaration of one parameter.
#[derive(Clone, Debug)]
pub struct ParamSpec {
    pub name: &'static str,
    pub ty: ParamType,
    pub default: ron::Value,
    pub doc: &'static str,
}

impl ParamSpec {
    pub fn bool(name: &'static str, default: bool, doc: &'static str) -> Self {
        ParamSpec { name, ty: ParamType::Bool, default: ron::Value::Bool(default), doc }
    }
    pub fn int(name: &'static str, default: i64, doc: &'static str) -> Self {
        ParamSpec { name, ty: ParamType::Int, default: ron::Value::Number(default.into()), doc }
    }
    pub fn float(name: &'static str, default: f64, doc: &'static str) -> Self {
        ParamSpec { name, ty: ParamType::Float, default: ron::Value::Number(default.into()), doc }
    }
    pub fn string(name: &'static str, default: &str, doc: &'static str) -> Self {
        ParamSpec { name, ty: ParamType::String, default: ron::Value::String(default.into()), doc }
    }
    pub fn path(name: &'static str, doc: &'static str) -> Self {
        ParamSpec { name, ty: ParamType::Path, default: ron::Value::String(String::new()), doc }
    }
    /// A folder parameter ([`ParamType::Folder`]) of which the node reads only `reads`.
    pub fn folder(name: &'static str, reads: &'static [&'static str], doc: &'static str) -> Self {
        ParamSpec { name, ty: ParamType::Folder(reads), default: ron::Value::String(String::new()), doc }
    }
    pub fn choice(
        name: &'static str,
        options: &'static [&'static str],
        default: &'static str,
        doc: &'static str,
    ) -> Self {
        ParamSpec { name, ty: ParamType::Choice(options), default: ron::Value::String(default.into()), doc }
    }
    pub fn vec3(name: &'static str, default: [f64; 3], doc: &'static str) -> Self {
        let v = default.iter().map(|x| ron::Value::Number((*x).into())).collect();
        ParamSpec { name, ty: ParamType::Vec3, default: ron::Value::Seq(v), doc }
    }
    pub fn string_list(name: &'static str, default: &[&str], doc: &'static str) -> Self {
        let v = default.iter().map(|x| ron::Value::String(x.to_string())).collect();
        ParamSpec { name, ty: ParamType::StringList, default: ron::Value::Seq(v), doc }
    }
    pub fn path_list(name: &'static str, doc: &'static str) -> Self {
        ParamSpec { name, ty: ParamType::PathList, default: ron::Value::Seq(Vec::new()), doc }
    }
    pub fn float_list(name: &'static str, default: &[f64], doc: &'static str) -> Self {
        let v = default.iter().map(|x| ron::Value::Number((*x).into())).collect();
        ParamSpec { name, ty: ParamType::FloatList, default: ron::Value::Seq(v), doc }
    }
}

/// A node's complete parameters (defaults merged with the graph's), name -> value.
/// Path parameters hold resolved paths.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Params {
    pub values: BTreeMap<String, ron::Value>,
}

impl Params {
    /// Canonical RON text of all parameters, `(a:1,b:"x")`, sorted by name.
    pub fn to_ron_struct(&self) -> String {
        let mut s = String::from("(");
        for (i, (k, v)) in self.values.iter().enumerate() {
            if i > 0 {
                s.push(',');
            }
            s.push_str(k);
            s.push(':');
            s.push_str(&ron::to_string(v).unwrap_or_default());
        }
        s.push(')');
        s
    }

    /// Decode into the node's typed parameter struct.
    pub fn decode<T: DeserializeOwned>(&self) -> Result<T, String> {
        ron::from_str(&self.to_ron_struct()).map_err(|e| e.code.to_string())
    }

    pub fn get(&self, name: &str) -> Option<&ron::Value> {
        self.values.get(name)
    }

    /// A path parameter as a path, `None` when empty.
    pub fn path(&self, name: &str) -> Option<PathBuf> {
        match self.values.get(name) {
            Some(ron::Value::String(s)) if !s.is_empty() => Some(PathBuf::from(s)),
            _ => None,
        }
    }
}
