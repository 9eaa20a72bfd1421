//! The page: one HTML file with its style and figures inline, so it opens
//! from a disk or a mail attachment without a network.

use std::fmt::Write;

pub fn escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            _ => out.push(c),
        }
    }
    out
}

const STYLE: &str = "body{font-family:sans-serif;margin:2em;max-width:1200px;color:#222}\
h1{font-size:1.5em}h2{border-bottom:1px solid #ccc;margin-top:2em}h3{margin-top:1.5em}\
.verdict{font-size:1.2em;padding:.6em 1em;border-radius:4px}.pass{background:#e3f4e3}.fail{background:#fbe0e0}\
.figs{display:flex;flex-wrap:wrap;gap:8px}figure{margin:0}\
table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #ddd;padding:2px 8px;text-align:right}\
th{background:#f4f4f4}td.l,th.l{text-align:left}.bar{background:#4a8;height:10px;display:inline-block}\
.dropped{color:#999}p.note{color:#555}";

/// A page under construction.
#[derive(Default)]
pub struct Page {
    body: String,
}

impl Page {
    pub fn heading(&mut self, level: u8, text: &str) {
        let _ = write!(self.body, "<h{level}>{}</h{level}>", escape(text));
    }

    pub fn paragraph(&mut self, text: &str) {
        let _ = write!(self.body, "<p>{}</p>", escape(text));
    }

    pub fn note(&mut self, text: &str) {
        let _ = write!(self.body, "<p class=\"note\">{}</p>", escape(text));
    }

    pub fn verdict(&mut self, passed: bool, text: &str) {
        let class = if passed { "pass" } else { "fail" };
        let _ = write!(self.body, "<p class=\"verdict {class}\" id=\"verdict\">{}</p>", escape(text));
    }

    /// Figures side by side; each is an `<svg>` from [`crate::plot`].
    pub fn figures(&mut self, svgs: Vec<String>) {
        self.body.push_str("<div class=\"figs\">");
        for svg in svgs {
            let _ = write!(self.body, "<figure class=\"plot\">{svg}</figure>");
        }
        self.body.push_str("</div>");
    }

    /// A table; cells are escaped, but for [`Cell::Bar`].
    pub fn table(&mut self, header: &[&str], rows: &[Vec<Cell>]) {
        self.body.push_str("<table><tr>");
        for (i, h) in header.iter().enumerate() {
            let class = if i == 0 { " class=\"l\"" } else { "" };
            let _ = write!(self.body, "<th{class}>{}</th>", escape(h));
        }
        self.body.push_str("</tr>");
        for row in rows {
            self.body.push_str("<tr>");
            for (i, c) in row.iter().enumerate() {
                let class = if i == 0 { " class=\"l\"" } else { "" };
                match c {
                    Cell::Text(t) => {
                        let _ = write!(self.body, "<td{class}>{}</td>", escape(t));
                    }
                    Cell::Muted(t) => {
                        let _ = write!(self.body, "<td class=\"dropped\">{}</td>", escape(t));
                    }
                    Cell::Bar(v) => {
                        let w = (v.clamp(0.0, 1.0) * 80.0).round();
                        let _ = write!(
                            self.body,
                            "<td class=\"l\"><span class=\"bar\" style=\"width:{w}px\"></span> {v:.2}</td>"
                        );
                    }
                }
            }
            self.body.push_str("</tr>");
        }
        self.body.push_str("</table>");
    }

    pub fn finish(self, title: &str) -> String {
        format!(
            "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>{}</title><style>{STYLE}</style></head><body><h1>{}</h1>{}</body></html>\n",
            escape(title),
            escape(title),
            self.body
        )
    }
}

pub enum Cell {
    Text(String),
    /// A value that was not applied (dropped, fixed).
    Muted(String),
    /// An estimability η in [0, 1] as a bar.
    Bar(f64),
}

pub fn text(s: impl Into<String>) -> Cell {
    Cell::Text(s.into())
}
