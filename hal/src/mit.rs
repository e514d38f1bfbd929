//! MIT-mode codec (being written).
