//! Keel's controller: a fixed-rate LIPM balance loop.
