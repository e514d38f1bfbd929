//! Bus load (being written).
