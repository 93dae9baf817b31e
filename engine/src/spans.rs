//! Source positions of values in a RON document, by path.
//!
//! `ron` reports positions only for syntax errors; validation errors (an unknown parameter,
//! a dangling port) must also point at a line and column. This scanner walks the RON text
//! once and records where each value and each map or struct key starts, keyed by its path
//! from the root (`nodes[3].params.count`). It assumes the text already parsed as RON.

use std::collections::HashMap;

/// One step of a path into a RON value.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub enum Step {
    Field(String),
    Index(usize),
}

/// A 1-based line and column.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Pos {
    pub line: usize,
    pub col: usize,
}

/// Where each value (and each key) of a document starts.
#[derive(Debug, Default)]
pub struct Spans {
    values: HashMap<Vec<Step>, Pos>,
    keys: HashMap<Vec<Step>, Pos>,
}

impl Spans {
    pub fn index(text: &str) -> Spans {
        let mut scanner = Scanner { chars: text.chars().collect(), at: 0, line: 1, col: 1, spans: Spans::default() };
        scanner.value(&mut Vec::new());
        scanner.spans
    }

    /// Position of the value at `path`, or of its nearest recorded ancestor.
    pub fn value(&self, path: &[Step]) -> Option<Pos> {
        (0..=path.len()).rev().find_map(|n| self.values.get(&path[..n]).copied())
    }

    /// Position of the key that introduces `path` (a field name), else of the value.
    pub fn key(&self, path: &[Step]) -> Option<Pos> {
        self.keys.get(path).copied().or_else(|| self.value(path))
    }
}

struct Scanner {
    chars: Vec<char>,
    at: usize,
    line: usize,
    col: usize,
    spans: Spans,
}

impl Scanner {
    fn peek(&self) -> Option<char> {
        self.chars.get(self.at).copied()
    }
    fn bump(&mut self) -> Option<char> {
        let c = self.peek()?;
        self.at += 1;
        if c == '\n' {
            self.line += 1;
            self.col = 1;
        } else {
            self.col += 1;
        }
        Some(c)
    }
    fn pos(&self) -> Pos {
        Pos { line: self.line, col: self.col }
    }
    fn skip_trivia(&mut self) {
        loop {
            match (self.peek(), self.chars.get(self.at + 1).copied()) {
                (Some(c), _) if c.is_whitespace() => {
                    self.bump();
                }
                (Some('/'), Some('/')) => {
                    while self.peek().is_some_and(|c| c != '\n') {
                        self.bump();
                    }
                }
                (Some('/'), Some('*')) => {
                    self.bump();
                    self.bump();
                    while self.peek().is_some()
                        && !(self.peek() == Some('*') && self.chars.get(self.at + 1) == Some(&'/'))
                    {
                        self.bump();
                    }
                    self.bump();
                    self.bump();
                }
                _ => return,
            }
        }
    }

    /// Scan one value, recording its start; returns a field name if it was an identifier
    /// or string (so the caller can use it as a key).
    fn value(&mut self, path: &mut Vec<Step>) -> Option<String> {
        self.skip_trivia();
        let here = self.pos();
        self.spans.values.entry(path.clone()).or_insert(here);
        match self.peek()? {
            '"' => Some(self.string()),
            '\'' => {
                self.bump();
                while let Some(c) = self.bump() {
                    if c == '\\' {
                        self.bump();
                    } else if c == '\'' {
                        break;
                    }
                }
                None
            }
            '(' => {
                self.sequence(path, ')');
                None
            }
            '[' => {
                self.sequence(path, ']');
                None
            }
            '{' => {
                self.sequence(path, '}');
                None
            }
            _ => {
                let word = self.word();
                self.skip_trivia();
                if self.peek() == Some('(') {
                    // A named struct or enum variant: `Name(...)`.
                    self.sequence(path, ')');
                    None
                } else {
                    Some(word)
                }
            }
        }
    }

    fn string(&mut self) -> String {
        let mut s = String::new();
        self.bump();
        while let Some(c) = self.bump() {
            match c {
                '\\' => {
                    if let Some(e) = self.bump() {
                        s.push(e);
                    }
                }
                '"' => break,
                c => s.push(c),
            }
        }
        s
    }

    fn word(&mut self) -> String {
        let mut s = String::new();
        while let Some(c) = self.peek() {
            if c.is_alphanumeric() || matches!(c, '_' | '.' | '-' | '+') {
                s.push(c);
                self.bump();
            } else {
                break;
            }
        }
        if s.is_empty() {
            // Not a token this scanner understands; step over it so scanning goes on.
            self.bump();
        }
        s
    }

    /// The contents of `(...)`, `[...]` or `{...}`: elements, `key: value` fields or entries.
    fn sequence(&mut self, path: &mut Vec<Step>, close: char) {
        self.bump();
        let mut index = 0;
        loop {
            self.skip_trivia();
            match self.peek() {
                None => return,
                Some(c) if c == close => {
                    self.bump();
                    return;
                }
                Some(',') => {
                    self.bump();
                    continue;
                }
                _ => {}
            }
            let start = self.pos();
            let saved = (self.at, self.line, self.col);
            // Scan a candidate key without recording it under a path.
            let mut scratch = Vec::new();
            let mut throwaway = Spans::default();
            std::mem::swap(&mut throwaway, &mut self.spans);
            let key = self.value(&mut scratch);
            std::mem::swap(&mut throwaway, &mut self.spans);
            self.skip_trivia();
            if self.peek() == Some(':') {
                self.bump();
                let step = Step::Field(key.unwrap_or_default());
                path.push(step);
                self.spans.keys.insert(path.clone(), start);
                self.value(path);
                path.pop();
            } else {
                (self.at, self.line, self.col) = saved;
                path.push(Step::Index(index));
                self.value(path);
                path.pop();
                index += 1;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_fields_elements_and_keys() {
        let text =
            "(\n  nodes: [\n    (id: \"a\", params: (count: 3)),\n    (id: \"b\", inputs: {\"x\": \"a.y\"}),\n  ],\n)";
        let spans = Spans::index(text);
        let f = |s: &str| Step::Field(s.into());
        assert_eq!(spans.value(&[f("nodes"), Step::Index(0)]), Some(Pos { line: 3, col: 5 }));
        assert_eq!(spans.key(&[f("nodes"), Step::Index(0), f("params"), f("count")]), Some(Pos { line: 3, col: 24 }));
        assert_eq!(spans.key(&[f("nodes"), Step::Index(1), f("inputs"), f("x")]), Some(Pos { line: 4, col: 24 }));
        // Unknown paths fall back to the nearest ancestor.
        assert_eq!(spans.value(&[f("nodes"), Step::Index(1), f("missing")]), Some(Pos { line: 4, col: 5 }));
    }
}
