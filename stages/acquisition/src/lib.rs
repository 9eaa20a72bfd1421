//! Where frames come from: a live instrument or GNSS/INS ([`acquire`]) or a
//! recording ([`replay`]). Both are stage kinds of the engine.

pub mod acquire;
pub mod replay;
