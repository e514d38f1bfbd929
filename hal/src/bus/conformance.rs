//! Bus conformance suite (being written).
