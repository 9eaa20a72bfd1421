//! The magpipe library behind the `magpipe` binary: the three calibration
//! stages run in order on a session ([`calibrate`]), and the comparison of a
//! calibration with the twin's truth ([`compare`]).

pub mod calibrate;
pub mod compare;
pub mod test_signal;
