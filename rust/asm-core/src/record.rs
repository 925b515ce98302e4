//! Configurations as plain text, for the recorded states of benchmarks: one header line
//! `D N box_length offset strain`, then one line per particle with its D coordinates and its
//! radius. Every number is written so that it reads back to the same bits.

use std::fmt::Write as _;

use crate::error::{AsmError, Result};

/// A configuration: positions, radii and the Lees–Edwards box.
#[derive(Clone, Debug, PartialEq)]
pub struct Configuration<const D: usize> {
    /// Positions.
    pub positions: Vec<[f64; D]>,
    /// Radii.
    pub radii: Vec<f64>,
    /// Box side.
    pub box_length: f64,
    /// Lees–Edwards offset.
    pub offset: f64,
    /// Accumulated strain.
    pub strain: f64,
}

impl<const D: usize> Configuration<D> {
    /// The text form.
    pub fn to_text(&self) -> String {
        let mut s = format!("{D} {} {:?} {:?} {:?}\n", self.radii.len(), self.box_length, self.offset, self.strain);
        for (p, r) in self.positions.iter().zip(&self.radii) {
            for x in p {
                write!(s, "{x:?} ").unwrap();
            }
            writeln!(s, "{r:?}").unwrap();
        }
        s
    }

    /// Reads the text form.
    pub fn from_text(text: &str) -> Result<Self> {
        let bad = |what: &str| AsmError::invalid("configuration", what, "the text form of `Configuration::to_text`");
        let mut lines = text.lines();
        let head: Vec<&str> = lines.next().ok_or_else(|| bad("empty"))?.split_whitespace().collect();
        let num = |s: &str| s.parse::<f64>().map_err(|_| bad(s));
        if head.len() != 5 || head[0] != D.to_string() {
            return Err(bad("header"));
        }
        let n: usize = head[1].parse().map_err(|_| bad(head[1]))?;
        let mut c = Configuration { positions: Vec::with_capacity(n), radii: Vec::with_capacity(n), box_length: num(head[2])?, offset: num(head[3])?, strain: num(head[4])? };
        for line in lines.take(n) {
            let v: Vec<f64> = line.split_whitespace().map(num).collect::<Result<_>>()?;
            if v.len() != D + 1 {
                return Err(bad(line));
            }
            let mut p = [0.0; D];
            p.copy_from_slice(&v[..D]);
            c.positions.push(p);
            c.radii.push(v[D]);
        }
        if c.radii.len() != n {
            return Err(bad("too few particle lines"));
        }
        Ok(c)
    }
}
