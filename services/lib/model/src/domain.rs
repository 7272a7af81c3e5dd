//! The domain of a raw reading: the values an instrument can report at all.

/// A finite reading outside every value its instrument reports (a wrong unit, a corrupt log):
/// unlike a reading the model cannot use (those give a [`crate::PoseError`]), it says the data
/// is not what it claims to be.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error("{field} = {value} lies outside {domain}")]
pub struct OutOfDomain {
    /// The field's name, as in the observations CSV.
    pub field: &'static str,
    pub value: f64,
    /// The domain, in words.
    pub domain: &'static str,
}
