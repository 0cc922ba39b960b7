//! A reader for the YAML subset of camera files: block maps and sequences by indentation,
//! flow sequences (possibly over several lines, nested), scalars (plain or quoted), tags
//! (ignored), comments, `%` directives and `---` / `...` markers.

/// A parsed YAML node.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    /// A scalar, unquoted.
    Scalar(String),
    /// A sequence.
    Seq(Vec<Value>),
    /// A map, in file order.
    Map(Vec<(String, Value)>),
    /// An empty value (`key:` with nothing under it).
    Null,
}

impl Value {
    /// Map entry by key.
    pub fn get(&self, key: &str) -> Option<&Value> {
        match self {
            Value::Map(m) => m.iter().find(|(k, _)| k == key).map(|(_, v)| v),
            _ => None,
        }
    }
    /// The map's entries.
    pub fn as_map(&self) -> Option<&[(String, Value)]> {
        match self {
            Value::Map(m) => Some(m),
            _ => None,
        }
    }
    /// The sequence's items.
    pub fn as_seq(&self) -> Option<&[Value]> {
        match self {
            Value::Seq(s) => Some(s),
            _ => None,
        }
    }
    /// The scalar text.
    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::Scalar(s) => Some(s),
            _ => None,
        }
    }
    /// The scalar as a number (YAML/OpenCV spellings: `1.`, `.5`, `1e-3`, `.nan`).
    pub fn as_f64(&self) -> Option<f64> {
        let s = self.as_str()?.trim();
        match s {
            ".nan" | ".NaN" | ".NAN" => return Some(f64::NAN),
            ".inf" | ".Inf" | "+.inf" => return Some(f64::INFINITY),
            "-.inf" | "-.Inf" => return Some(f64::NEG_INFINITY),
            _ => {}
        }
        s.parse::<f64>().ok()
    }
}

struct Line {
    no: usize,
    indent: usize,
    text: String,
}

/// Strip a comment: `#` at the start or after whitespace, outside quotes.
fn strip_comment(s: &str) -> &str {
    let mut quote: Option<char> = None;
    let mut prev_ws = true;
    for (i, c) in s.char_indices() {
        match quote {
            Some(q) if c == q => quote = None,
            Some(_) => {}
            None if c == '"' || c == '\'' => quote = Some(c),
            None if c == '#' && prev_ws => return &s[..i],
            None => {}
        }
        prev_ws = c.is_whitespace();
    }
    s
}

fn unquote(s: &str) -> String {
    let t = s.trim();
    if t.len() >= 2
        && ((t.starts_with('"') && t.ends_with('"')) || (t.starts_with('\'') && t.ends_with('\'')))
    {
        t[1..t.len() - 1].to_string()
    } else {
        t.to_string()
    }
}

/// Drop a leading tag (`!!opencv-matrix`, `!foo`).
fn strip_tag(s: &str) -> &str {
    let t = s.trim_start();
    if t.starts_with('!') {
        match t.find(char::is_whitespace) {
            Some(i) => t[i..].trim_start(),
            None => "",
        }
    } else {
        t
    }
}

/// Split `key: value` at the first `: ` (or a trailing `:`) outside quotes and brackets.
fn split_key(s: &str) -> Option<(String, &str)> {
    let mut quote: Option<char> = None;
    let mut depth = 0i32;
    let b = s.as_bytes();
    for (i, c) in s.char_indices() {
        match quote {
            Some(q) if c == q => quote = None,
            Some(_) => {}
            None => match c {
                '"' | '\'' if i == 0 => quote = Some(c),
                '[' | '{' => depth += 1,
                ']' | '}' => depth -= 1,
                ':' if depth == 0 && (i + 1 == b.len() || b[i + 1] == b' ') => {
                    return Some((unquote(&s[..i]), s[i + 1..].trim()));
                }
                _ => {}
            },
        }
    }
    None
}

/// Parse a flow sequence `[a, b, [c, d]]`; returns the value and the rest of the text.
fn flow(s: &str) -> Result<(Value, &str), String> {
    let s = s.trim_start();
    if let Some(rest) = s.strip_prefix('[') {
        let mut items = Vec::new();
        let mut rest = rest.trim_start();
        loop {
            if let Some(r) = rest.strip_prefix(']') {
                return Ok((Value::Seq(items), r));
            }
            let (v, r) = flow(rest)?;
            items.push(v);
            let r = r.trim_start();
            if let Some(r2) = r.strip_prefix(',') {
                rest = r2.trim_start();
            } else if r.starts_with(']') {
                rest = r;
            } else {
                return Err(format!("expected `,` or `]` in a flow sequence near {r:?}"));
            }
        }
    } else if s.starts_with('{') {
        Err("flow maps `{...}` are not supported in camera files".into())
    } else {
        let end = s.find([',', ']']).unwrap_or(s.len());
        Ok((Value::Scalar(unquote(&s[..end])), &s[end..]))
    }
}

fn scalar_or_flow(v: &str, no: usize) -> Result<Value, (usize, String)> {
    let v = strip_tag(v);
    if v.is_empty() {
        Ok(Value::Null)
    } else if v.starts_with('[') || v.starts_with('{') {
        let (val, rest) = flow(v).map_err(|e| (no, e))?;
        if !rest.trim().is_empty() {
            return Err((no, format!("text after a flow sequence: {:?}", rest.trim())));
        }
        Ok(val)
    } else {
        Ok(Value::Scalar(unquote(v)))
    }
}

/// Parse a document.
pub fn parse(text: &str) -> Result<Value, (usize, String)> {
    let mut lines: Vec<Line> = Vec::new();
    let mut pending: Option<Line> = None;
    let mut depth = 0i32;
    for (i, raw) in text.lines().enumerate() {
        let no = i + 1;
        let l = strip_comment(raw.trim_end_matches('\r'));
        if pending.is_none() {
            let t = l.trim();
            if t.is_empty() || t.starts_with('%') || t == "---" || t == "..." {
                continue;
            }
            let indent = l.len() - l.trim_start_matches(' ').len();
            if l[indent..].starts_with('\t') {
                return Err((no, "tab used for indentation".into()));
            }
            pending = Some(Line {
                no,
                indent,
                text: l.trim().to_string(),
            });
        } else if let Some(p) = pending.as_mut() {
            p.text.push(' ');
            p.text.push_str(l.trim());
        }
        // A flow sequence may continue over lines: join until brackets balance.
        let p = pending.as_ref().map(|p| p.text.clone()).unwrap_or_default();
        depth = bracket_depth(&p);
        if depth <= 0 {
            if let Some(p) = pending.take() {
                lines.push(p);
            }
        }
    }
    if let Some(p) = pending {
        if depth > 0 {
            return Err((p.no, "unclosed `[`".into()));
        }
        lines.push(p);
    }
    if lines.is_empty() {
        return Ok(Value::Null);
    }
    let mut pos = 0;
    let v = block(&lines, &mut pos, lines[0].indent)?;
    if pos < lines.len() {
        return Err((lines[pos].no, "unexpected indentation".into()));
    }
    Ok(v)
}

fn bracket_depth(s: &str) -> i32 {
    let mut d = 0;
    let mut quote: Option<char> = None;
    for c in s.chars() {
        match quote {
            Some(q) if c == q => quote = None,
            Some(_) => {}
            None => match c {
                '"' | '\'' => quote = Some(c),
                '[' | '{' => d += 1,
                ']' | '}' => d -= 1,
                _ => {}
            },
        }
    }
    d
}

fn is_item(t: &str) -> bool {
    t == "-" || t.starts_with("- ")
}

/// A block (map or sequence) whose lines sit at `indent`.
fn block(lines: &[Line], pos: &mut usize, indent: usize) -> Result<Value, (usize, String)> {
    if is_item(&lines[*pos].text) {
        let mut items = Vec::new();
        while *pos < lines.len() && lines[*pos].indent == indent && is_item(&lines[*pos].text) {
            let l = &lines[*pos];
            let rest = l.text[1..].trim_start().to_string();
            let no = l.no;
            *pos += 1;
            if rest.is_empty() {
                items.push(child(lines, pos, indent, no)?);
            } else if split_key(&rest).is_some() && !rest.starts_with('[') {
                // "- key: value" opens a map whose keys sit two columns in.
                let inner = vec![Line {
                    no,
                    indent: indent + 2,
                    text: rest,
                }];
                let mut merged: Vec<Line> = inner;
                while *pos < lines.len() && lines[*pos].indent > indent {
                    let l2 = &lines[*pos];
                    merged.push(Line {
                        no: l2.no,
                        indent: l2.indent,
                        text: l2.text.clone(),
                    });
                    *pos += 1;
                }
                let mut p2 = 0;
                items.push(block(&merged, &mut p2, indent + 2)?);
            } else {
                items.push(scalar_or_flow(&rest, no)?);
            }
        }
        return Ok(Value::Seq(items));
    }
    let mut map = Vec::new();
    while *pos < lines.len() && lines[*pos].indent == indent {
        let l = &lines[*pos];
        if is_item(&l.text) {
            return Err((l.no, "a list item where a key was expected".into()));
        }
        let (key, val) = split_key(&l.text)
            .ok_or_else(|| (l.no, format!("expected `key: value`, found {:?}", l.text)))?;
        let no = l.no;
        *pos += 1;
        let v = strip_tag(val);
        let value = if v.is_empty() {
            child(lines, pos, indent, no)?
        } else {
            scalar_or_flow(v, no)?
        };
        map.push((key, value));
    }
    Ok(Value::Map(map))
}

/// The value under a `key:` or `-` line: a deeper block, a sequence at the same indent
/// (allowed under a map key), or nothing.
fn child(
    lines: &[Line],
    pos: &mut usize,
    indent: usize,
    _no: usize,
) -> Result<Value, (usize, String)> {
    match lines.get(*pos) {
        Some(n) if n.indent > indent => block(lines, pos, n.indent),
        Some(n) if n.indent == indent && is_item(&n.text) => block(lines, pos, indent),
        _ => Ok(Value::Null),
    }
}
