//! A classic CAN frame as plain `Copy` data: what the codecs produce and the buses carry.

/// A classic CAN 2.0 frame (up to 8 data bytes).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct CanFrame {
    /// Identifier: 11 bits for standard frames, 29 for extended.
    pub id: u32,
    /// Data length, 0..=8.
    pub len: u8,
    /// Data bytes; bytes at and beyond `len` are zero.
    pub data: [u8; 8],
    /// Extended (29-bit) identifier.
    pub extended: bool,
    /// Remote transmission request.
    pub rtr: bool,
}

impl CanFrame {
    /// A standard data frame; `None` when the id exceeds 11 bits or `data` exceeds 8 bytes.
    pub fn new(id: u16, data: &[u8]) -> Option<Self> {
        if id > 0x7FF || data.len() > 8 {
            return None;
        }
        let mut d = [0u8; 8];
        d[..data.len()].copy_from_slice(data);
        Some(Self {
            id: u32::from(id),
            len: data.len() as u8,
            data: d,
            extended: false,
            rtr: false,
        })
    }

    /// Any frame from its parts (extended ids, remote frames); `data` beyond 8 bytes is cut and
    /// a remote frame carries no data, only its length.
    pub fn from_parts(id: u32, data: &[u8], extended: bool, rtr: bool) -> Self {
        let n = data.len().min(8);
        let mut d = [0u8; 8];
        if !rtr {
            d[..n].copy_from_slice(&data[..n]);
        }
        Self {
            id,
            len: n as u8,
            data: d,
            extended,
            rtr,
        }
    }

    /// The valid data bytes.
    pub fn payload(&self) -> &[u8] {
        &self.data[..usize::from(self.len.min(8))]
    }

    /// The 11-bit id of a standard data frame, `None` for extended or remote frames.
    pub fn standard_id(&self) -> Option<u16> {
        (!self.extended && !self.rtr && self.id <= 0x7FF).then_some(self.id as u16)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn new_rejects_ids_beyond_eleven_bits_and_long_data() {
        assert!(CanFrame::new(0x800, &[]).is_none());
        assert!(CanFrame::new(1, &[0; 9]).is_none());
        let f = CanFrame::new(0x7FF, &[1, 2, 3]).unwrap();
        assert_eq!(f.payload(), &[1, 2, 3]);
        assert_eq!(f.standard_id(), Some(0x7FF));
    }

    #[test]
    fn extended_and_remote_frames_have_no_standard_id() {
        let mut f = CanFrame::new(5, &[]).unwrap();
        f.extended = true;
        assert_eq!(f.standard_id(), None);
        f.extended = false;
        f.rtr = true;
        assert_eq!(f.standard_id(), None);
    }
}
