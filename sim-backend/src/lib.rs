//! Keel's plant: a LIPM biped that answers on the CAN bus exactly as MIT-mode joint drivers do.
