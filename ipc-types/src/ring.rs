//! A broadcast ring in shared memory, for streams where every sample matters: CAN frames on the
//! emulated bus, controller telemetry, plant ground truth.
//!
//! Why not iceoryx2 publish-subscribe: in iceoryx2 0.10 every `loan_uninit` heap-allocates a
//! small reference-counted state (`ChunkMutSharedState::new` → `Rc::new`), and nothing may
//! allocate on the controller's and hal's tick paths. This ring allocates nothing after `open`:
//! writers claim a slot with one `fetch_add`, write it under a per-slot sequence word (a seqlock
//! of atomic words, so readers never see a torn sample), and readers keep their own position. Any
//! number of writers and readers, in any processes; a reader that falls a whole ring behind is told
//! how many samples it lost. Wake-ups are separate (iceoryx2 events), so a reader can wait in
//! `ppoll` together with other descriptors.

use std::marker::PhantomData;
use std::sync::atomic::{AtomicU64, Ordering, fence};

/// Plain data a ring may carry: rebuilt from bytes another process wrote, so every bit pattern
/// of `size_of::<Self>()` bytes must be a valid value (no `bool`, `char`, enums, references or
/// pointers), and the layout fixed (`#[repr(C)]`).
///
/// ```compile_fail
/// // A bool read back from shared bytes could be 2: not a ring sample.
/// let _ = ipc_types::ring::ShmRing::<bool>::open("doc", "bool", 4);
/// ```
///
/// # Safety
/// The implementer promises the above.
pub unsafe trait Pod: Copy + 'static {}

// SAFETY: repr(C) structs of integers, floats and arrays of them; every status or kind field is
// a plain integer decoded with a fallback for unknown values.
unsafe impl Pod for crate::ControllerTelemetry {}
// SAFETY: as above.
unsafe impl Pod for crate::HalTelemetry {}
// SAFETY: as above.
unsafe impl Pod for crate::PlantTruth {}
// SAFETY: as above.
unsafe impl Pod for crate::timing::TimingSample {}

/// The type's identity in a ring's header: FNV-1a of its name and size, so that a reader built
/// with another sample type (or another version of it) is refused.
fn type_hash<T: Pod>() -> u64 {
    let name = std::any::type_name::<T>();
    name.bytes()
        .chain(std::mem::size_of::<T>().to_le_bytes())
        .fold(0xcbf2_9ce4_8422_2325_u64, |h, b| {
            (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3)
        })
}

const MAGIC: u64 = 0x4B45_454C_5249_4E47; // "KEELRING"
const HEADER_WORDS: usize = 8;
/// Largest sample a ring carries, bytes.
pub const MAX_SAMPLE_BYTES: usize = 1024;

/// Error opening a ring.
#[derive(Debug, thiserror::Error)]
#[error("shared-memory ring `{path}`: {reason}")]
pub struct RingError {
    /// The file under /dev/shm.
    pub path: String,
    /// What failed.
    pub reason: String,
}

/// The reason a [`RingView`] gives for a ring whose writer has not written its header yet.
const NOT_INITIALISED: &str = "is not initialised yet (its writer is starting): try again";

/// The reason a [`RingView`] gives for a ring that does not exist.
const MISSING: &str = "does not exist (is the daemon that writes it running?)";

impl RingError {
    /// Whether the ring exists but its writer is still creating it (worth a retry).
    pub fn is_not_initialised(&self) -> bool {
        self.reason == NOT_INITIALISED
    }

    /// Whether the ring does not exist (yet: its writer may not have started).
    pub fn is_missing(&self) -> bool {
        self.reason == MISSING
    }
}

/// What [`RingReader::pop`] found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pop<T> {
    /// The next sample.
    Sample(T),
    /// Nothing new.
    Empty,
    /// The reader fell this many samples behind and skipped them.
    Lost(u64),
}

struct Mapping {
    base: *mut AtomicU64,
    len_bytes: usize,
}

impl Drop for Mapping {
    fn drop(&mut self) {
        // SAFETY: base/len come from a successful mmap.
        unsafe { libc::munmap(self.base.cast(), self.len_bytes) };
    }
}

/// One process's handle on a ring of `T` samples.
pub struct ShmRing<T: Pod> {
    map: Mapping,
    capacity: u64,
    slot_words: usize,
    _t: PhantomData<T>,
}

/// A reader's position in a ring.
pub struct RingReader<T: Pod> {
    ring: ShmRing<T>,
    next: u64,
}

/// A ring file's path and layout, before it is opened.
struct RingFile {
    path: String,
    cpath: std::ffi::CString,
    /// Words per slot (sequence word and sample).
    slot_words: usize,
    /// Bytes of the whole file.
    len_bytes: usize,
}

impl RingFile {
    /// Ring `name` of `instance` with room for `capacity` samples of `T`.
    fn of<T: Pod>(instance: &str, name: &str, capacity: usize) -> Result<Self, RingError> {
        let path = ring_path(instance, name);
        let size = std::mem::size_of::<T>();
        let cpath = std::ffi::CString::new(path.clone());
        let fail = |reason: String| RingError {
            path: path.clone(),
            reason,
        };
        if size > MAX_SAMPLE_BYTES || capacity == 0 {
            return Err(fail(format!(
                "sample of {size} bytes or capacity {capacity} unsupported"
            )));
        }
        let cpath = cpath.map_err(|e| fail(e.to_string()))?;
        let slot_words = 1 + size.div_ceil(8);
        Ok(Self {
            path,
            cpath,
            slot_words,
            len_bytes: 8 * (HEADER_WORDS + slot_words * capacity),
        })
    }

    /// An error opening this file.
    fn err(&self, reason: String) -> RingError {
        RingError {
            path: self.path.clone(),
            reason,
        }
    }
}

/// The header words a ring of `T` records: magic, slot words, capacity, (word 3: the write
/// index), sample size, type hash.
fn header<T: Pod>(slot_words: usize, capacity: usize) -> [(usize, u64); 5] {
    [
        (0, MAGIC),
        (1, slot_words as u64),
        (2, capacity as u64),
        (4, std::mem::size_of::<T>() as u64),
        (5, type_hash::<T>()),
    ]
}

/// `fstat` of `fd`, closing it when that fails.
///
/// # Safety
/// `fd` is an open descriptor this caller owns.
unsafe fn stat_or_close(fd: libc::c_int) -> Result<libc::stat, String> {
    // SAFETY: `st` is plain data fstat fills; `fd` is ours (the caller's promise).
    unsafe {
        let mut st: libc::stat = std::mem::zeroed();
        if libc::fstat(fd, &mut st) != 0 {
            let e = std::io::Error::last_os_error();
            libc::close(fd);
            return Err(format!("fstat: {e}"));
        }
        Ok(st)
    }
}

/// Maps the first `len` bytes of `fd` shared with protection `prot`, and closes `fd`.
///
/// # Safety
/// `fd` is an open descriptor this caller owns, of a file at least `len` bytes long.
unsafe fn map_and_close(
    fd: libc::c_int,
    len: usize,
    prot: libc::c_int,
) -> Result<*mut AtomicU64, String> {
    // SAFETY: a fresh mapping of the caller's descriptor; nothing else is touched.
    unsafe {
        let p = libc::mmap(std::ptr::null_mut(), len, prot, libc::MAP_SHARED, fd, 0);
        libc::close(fd);
        if p == libc::MAP_FAILED {
            return Err(format!("mmap: {}", std::io::Error::last_os_error()));
        }
        Ok(p.cast::<AtomicU64>())
    }
}

/// Whether this process is in group `gid` (its effective group or a supplementary one).
fn in_group(gid: libc::gid_t) -> bool {
    // SAFETY: getegid has no preconditions; getgroups writes at most `n` entries into `groups`.
    unsafe {
        if libc::getegid() == gid {
            return true;
        }
        let n = libc::getgroups(0, std::ptr::null_mut());
        if n <= 0 {
            return false;
        }
        let mut groups = vec![0 as libc::gid_t; n as usize];
        let n = libc::getgroups(n, groups.as_mut_ptr());
        n > 0 && groups[..n as usize].contains(&gid)
    }
}

/// The `/dev/shm` path of ring `name` of `instance`.
pub fn ring_path(instance: &str, name: &str) -> String {
    let clean: String = name
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '_' })
        .collect();
    format!("/dev/shm/keel_{instance}_ring_{clean}")
}

/// Removes every ring file of `instance` (after a run).
pub fn remove_rings(instance: &str) {
    let prefix = format!("keel_{instance}_ring_");
    if let Ok(dir) = std::fs::read_dir("/dev/shm") {
        for e in dir.flatten() {
            if e.file_name().to_string_lossy().starts_with(&prefix) {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
}

impl<T: Pod> ShmRing<T> {
    /// Opens (creating when absent) ring `name` of `instance` with room for `capacity` samples.
    /// Every opener must agree on `T` and `capacity`: the header records the sample's size and
    /// type, and a ring with others is refused. A ring file is created exclusively (`O_EXCL`,
    /// mode 0640: this user writes, its group may read through a [`RingView`]); an existing one
    /// is used only when this user owns it, nobody else may write it, and it has the ring's
    /// full size (a file pre-created by another user, or cut short, is refused, so it can
    /// neither feed a daemon samples nor crash it by being truncated). Either way the file is
    /// left at mode 0640 exactly (not the umask's, nor an older version's 0600).
    pub fn open(instance: &str, name: &str, capacity: usize) -> Result<Self, RingError> {
        let file = RingFile::of::<T>(instance, name, capacity)?;
        let err = |reason: String| file.err(reason);
        let (slot_words, len_bytes, cpath) = (file.slot_words, file.len_bytes, &file.cpath);
        let flags = libc::O_RDWR | libc::O_CLOEXEC | libc::O_NOFOLLOW;
        // SAFETY: plain syscalls on a path we own; the mapping is checked before use.
        let (base, created) = unsafe {
            let mut created = true;
            let mut fd = libc::open(cpath.as_ptr(), flags | libc::O_CREAT | libc::O_EXCL, 0o640);
            if fd < 0 && std::io::Error::last_os_error().kind() == std::io::ErrorKind::AlreadyExists
            {
                created = false;
                fd = libc::open(cpath.as_ptr(), flags);
            }
            if fd < 0 {
                return Err(err(format!("open: {}", std::io::Error::last_os_error())));
            }
            let st = stat_or_close(fd).map_err(err)?;
            if !created {
                let refuse = if st.st_uid != libc::geteuid() {
                    Some(format!(
                        "is owned by uid {}, not this user (uid {}): refusing a ring someone else made",
                        st.st_uid,
                        libc::geteuid()
                    ))
                } else if st.st_mode & 0o022 != 0 {
                    Some(format!(
                        "is writable by others (mode {:o}): refusing it",
                        st.st_mode & 0o777
                    ))
                } else if (st.st_size as usize) < len_bytes {
                    Some(format!(
                        "is {} bytes, a ring of this layout needs {len_bytes}: cut short, or from another version; remove it",
                        st.st_size
                    ))
                } else {
                    None
                };
                if let Some(reason) = refuse {
                    libc::close(fd);
                    return Err(err(format!("exists and {reason}")));
                }
            } else if libc::ftruncate(fd, len_bytes as libc::off_t) != 0 {
                // Growing a fresh file zero-fills it, and all-zero is a valid empty ring.
                let e = std::io::Error::last_os_error();
                libc::close(fd);
                libc::unlink(cpath.as_ptr());
                return Err(err(format!("ftruncate: {e}")));
            }
            // Exactly 0640, whatever the umask took from a new file (a user's umask 077 would
            // hide it from the group) and whatever an older Keel left on an existing one (0600).
            if st.st_mode & 0o777 != 0o640 && libc::fchmod(fd, 0o640) != 0 {
                let e = std::io::Error::last_os_error();
                libc::close(fd);
                return Err(err(format!("fchmod 0640: {e}")));
            }
            let base =
                map_and_close(fd, len_bytes, libc::PROT_READ | libc::PROT_WRITE).map_err(err)?;
            (base, created)
        };
        let ring = Self {
            map: Mapping { base, len_bytes },
            capacity: capacity as u64,
            slot_words,
            _t: PhantomData,
        };
        // Header: magic, slot words, capacity, (write index), sample size, type hash. The
        // creator writes them; an opener may race it and see zeros for a moment, so each word
        // is settled with a compare-exchange from zero.
        let geometry = header::<T>(slot_words, capacity);
        for (i, want) in geometry {
            match ring
                .word(i)
                .compare_exchange(0, want, Ordering::AcqRel, Ordering::Acquire)
            {
                Ok(_) => {}
                Err(have) if have == want => {}
                Err(have) => {
                    return Err(err(format!(
                        "exists with a different layout (header word {i} is {have:#x}, expected {want:#x}{}): another sample type, capacity or version? remove it",
                        if created {
                            ""
                        } else {
                            "; sample size and type are words 4 and 5"
                        }
                    )));
                }
            }
        }
        Ok(ring)
    }

    fn word(&self, i: usize) -> &AtomicU64 {
        // SAFETY: callers stay within the mapping (header words and slot words).
        unsafe { &*self.map.base.add(i) }
    }

    fn write_index(&self) -> &AtomicU64 {
        self.word(3)
    }

    fn slot(&self, index: u64) -> usize {
        HEADER_WORDS + (index % self.capacity) as usize * self.slot_words
    }

    /// Appends one sample. allocates: no, blocks: no.
    pub fn push(&self, value: &T) {
        let idx = self.write_index().fetch_add(1, Ordering::AcqRel);
        let s = self.slot(idx);
        let mut words = [0u64; MAX_SAMPLE_BYTES / 8];
        // SAFETY: T is Copy plain data no larger than the buffer.
        unsafe {
            std::ptr::copy_nonoverlapping(
                (value as *const T).cast::<u8>(),
                words.as_mut_ptr().cast::<u8>(),
                std::mem::size_of::<T>(),
            );
        }
        self.word(s).store(2 * idx + 1, Ordering::Release);
        fence(Ordering::Release);
        for (k, w) in words[..self.slot_words - 1].iter().enumerate() {
            self.word(s + 1 + k).store(*w, Ordering::Relaxed);
        }
        self.word(s).store(2 * idx + 2, Ordering::Release);
    }

    /// A reader positioned at the newest end: it sees samples pushed from now on.
    pub fn into_reader(self) -> RingReader<T> {
        // (Relaxed loads, each followed by an acquire fence where ordering matters: a reader may
        // map the ring read-only, and only relaxed atomic loads are sound on read-only memory.)
        let next = self.write_index().load(Ordering::Relaxed);
        fence(Ordering::Acquire);
        RingReader { ring: self, next }
    }
}

impl<T: Pod> RingReader<T> {
    /// Appends one sample (a reader may write too, e.g. a bus endpoint). allocates: no.
    pub fn push(&self, value: &T) {
        self.ring.push(value);
    }

    /// The next sample, if any. allocates: no, blocks: no.
    pub fn pop(&mut self) -> Pop<T> {
        let r = &self.ring;
        let written = r.write_index().load(Ordering::Relaxed);
        fence(Ordering::Acquire);
        if self.next >= written {
            return Pop::Empty;
        }
        if written - self.next > r.capacity {
            let lost = written - r.capacity - self.next;
            self.next = written - r.capacity;
            return Pop::Lost(lost);
        }
        let s = r.slot(self.next);
        let want = 2 * self.next + 2;
        let before = r.word(s).load(Ordering::Relaxed);
        fence(Ordering::Acquire);
        if before < want {
            return Pop::Empty; // claimed but still being written
        }
        if before > want {
            // Overwritten by a writer a whole ring ahead.
            let lost = 1;
            self.next += 1;
            return Pop::Lost(lost);
        }
        let mut words = [0u64; MAX_SAMPLE_BYTES / 8];
        for (k, w) in words[..r.slot_words - 1].iter_mut().enumerate() {
            *w = r.word(s + 1 + k).load(Ordering::Relaxed);
        }
        fence(Ordering::Acquire);
        if r.word(s).load(Ordering::Relaxed) != want {
            self.next += 1;
            return Pop::Lost(1);
        }
        self.next += 1;
        // SAFETY: the words hold the bytes of a T written by push.
        Pop::Sample(unsafe { std::ptr::read_unaligned(words.as_ptr().cast::<T>()) })
    }
}

/// A read-only reader of a ring that exists: what a monitoring tool opens, also as another user
/// of the ring owner's group (rings are created mode 0640). It maps the file read-only, so it
/// can neither write samples nor disturb the writers, and it never creates a ring.
pub struct RingView<T: Pod> {
    reader: RingReader<T>,
}

impl<T: Pod> RingView<T> {
    /// Opens ring `name` of `instance` for reading, positioned at its newest end. The file must
    /// exist, have the ring's full size and a header for `T` and `capacity`, and be writable by
    /// its owner alone; one owned by another user is read only when it is shared with one of this
    /// process's groups and with nobody else (so a stranger's file cannot pass for a daemon's).
    pub fn open(instance: &str, name: &str, capacity: usize) -> Result<Self, RingError> {
        let file = RingFile::of::<T>(instance, name, capacity)?;
        let err = |reason: String| file.err(reason);
        let (slot_words, len_bytes, cpath) = (file.slot_words, file.len_bytes, &file.cpath);
        // SAFETY: plain syscalls; the read-only mapping is checked before use.
        let base = unsafe {
            let fd = libc::open(
                cpath.as_ptr(),
                libc::O_RDONLY | libc::O_CLOEXEC | libc::O_NOFOLLOW,
            );
            if fd < 0 {
                let e = std::io::Error::last_os_error();
                return Err(err(match e.kind() {
                    std::io::ErrorKind::NotFound => MISSING.to_string(),
                    std::io::ErrorKind::PermissionDenied => format!(
                        "open: {e}: the ring is readable by its owner and its owner's group only (docs/deploy.md, Shared-memory permissions)"
                    ),
                    _ => format!("open: {e}"),
                }));
            }
            let st = stat_or_close(fd).map_err(err)?;
            let refuse = if st.st_mode & 0o022 != 0 {
                Some(format!(
                    "is writable by others than its owner (mode {:o}): refusing it",
                    st.st_mode & 0o777
                ))
            } else if st.st_uid != libc::geteuid()
                && (st.st_mode & 0o007 != 0 || !in_group(st.st_gid))
            {
                Some(format!(
                    "is owned by uid {} and not shared with this user's groups alone (gid {}, mode {:o}): refusing it",
                    st.st_uid,
                    st.st_gid,
                    st.st_mode & 0o777
                ))
            } else if st.st_size == 0 {
                // Its writer created it and has not sized it yet.
                libc::close(fd);
                return Err(err(NOT_INITIALISED.to_string()));
            } else if (st.st_size as usize) < len_bytes {
                Some(format!(
                    "is {} bytes, a ring of this layout needs {len_bytes}: cut short, or from another version",
                    st.st_size
                ))
            } else {
                None
            };
            if let Some(reason) = refuse {
                libc::close(fd);
                return Err(err(format!("exists and {reason}")));
            }
            map_and_close(fd, len_bytes, libc::PROT_READ).map_err(err)?
        };
        let ring = ShmRing::<T> {
            map: Mapping { base, len_bytes },
            capacity: capacity as u64,
            slot_words,
            _t: PhantomData,
        };
        for (i, want) in header::<T>(slot_words, capacity) {
            let have = ring.word(i).load(Ordering::Relaxed);
            if have == 0 {
                return Err(err(NOT_INITIALISED.to_string()));
            }
            if have != want {
                return Err(err(format!(
                    "has a different layout (header word {i} is {have:#x}, expected {want:#x}; sample size and type are words 4 and 5): another sample type, capacity or version?"
                )));
            }
        }
        fence(Ordering::Acquire);
        Ok(Self {
            reader: ring.into_reader(),
        })
    }

    /// The next sample, if any. allocates: no, blocks: no.
    pub fn pop(&mut self) -> Pop<T> {
        self.reader.pop()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, Clone, Copy, PartialEq)]
    #[repr(C)]
    struct S {
        a: u64,
        b: [f64; 5],
        c: u8,
    }
    // SAFETY: integers and floats only.
    unsafe impl Pod for S {}

    #[derive(Debug, Clone, Copy, PartialEq)]
    #[repr(C)]
    struct Other {
        a: u64,
        b: [f64; 5],
        c: u8,
    }
    // SAFETY: integers and floats only.
    unsafe impl Pod for Other {}

    fn s(a: u64) -> S {
        S {
            a,
            b: [a as f64; 5],
            c: a as u8,
        }
    }

    fn name(tag: &str) -> (String, String) {
        // One instance per test: remove_rings at the end must not touch a parallel test's files.
        (
            format!("ringtest{}{tag}", std::process::id()),
            tag.to_string(),
        )
    }

    #[test]
    fn samples_arrive_in_order_to_every_reader() {
        let (i, n) = name("order");
        let w = ShmRing::<S>::open(&i, &n, 16).unwrap();
        let mut r1 = ShmRing::<S>::open(&i, &n, 16).unwrap().into_reader();
        let mut r2 = ShmRing::<S>::open(&i, &n, 16).unwrap().into_reader();
        for k in 1..=10 {
            w.push(&s(k));
        }
        for r in [&mut r1, &mut r2] {
            for k in 1..=10 {
                assert_eq!(r.pop(), Pop::Sample(s(k)));
            }
            assert_eq!(r.pop(), Pop::Empty);
        }
        remove_rings(&i);
    }

    #[test]
    fn a_reader_a_whole_ring_behind_is_told_what_it_lost() {
        let (i, n) = name("lost");
        let w = ShmRing::<S>::open(&i, &n, 8).unwrap();
        let mut r = ShmRing::<S>::open(&i, &n, 8).unwrap().into_reader();
        for k in 0..20 {
            w.push(&s(k));
        }
        assert_eq!(r.pop(), Pop::Lost(12));
        for k in 12..20 {
            assert_eq!(r.pop(), Pop::Sample(s(k)));
        }
        remove_rings(&i);
    }

    #[test]
    fn a_new_reader_starts_at_the_newest_end() {
        let (i, n) = name("late");
        let w = ShmRing::<S>::open(&i, &n, 8).unwrap();
        w.push(&s(1));
        let mut r = ShmRing::<S>::open(&i, &n, 8).unwrap().into_reader();
        assert_eq!(r.pop(), Pop::Empty);
        w.push(&s(2));
        assert_eq!(r.pop(), Pop::Sample(s(2)));
        remove_rings(&i);
    }

    #[test]
    fn a_ring_opened_with_another_layout_is_refused() {
        let (i, n) = name("layout");
        let _a = ShmRing::<S>::open(&i, &n, 16).unwrap();
        let e = ShmRing::<S>::open(&i, &n, 8).err().unwrap();
        assert!(e.reason.contains("different layout"), "{e}");
        remove_rings(&i);
    }

    #[test]
    fn a_ring_of_another_sample_type_of_the_same_size_is_refused() {
        let (i, n) = name("type");
        let _a = ShmRing::<S>::open(&i, &n, 8).unwrap();
        let e = ShmRing::<Other>::open(&i, &n, 8).err().unwrap();
        assert!(e.reason.contains("header word 5"), "{e}");
        remove_rings(&i);
    }

    #[test]
    fn a_file_cut_short_or_writable_by_others_is_refused() {
        let (i, n) = name("short");
        let path = ring_path(&i, &n);
        let a = ShmRing::<S>::open(&i, &n, 8).unwrap();
        drop(a);
        let f = std::fs::OpenOptions::new().write(true).open(&path).unwrap();
        f.set_len(64).unwrap();
        let e = ShmRing::<S>::open(&i, &n, 8).err().unwrap();
        assert!(e.reason.contains("cut short"), "{e}");
        remove_rings(&i);
        let _a = ShmRing::<S>::open(&i, &n, 8).unwrap();
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o666)).unwrap();
        let e = ShmRing::<S>::open(&i, &n, 8).err().unwrap();
        assert!(e.reason.contains("writable by others"), "{e}");
        remove_rings(&i);
    }

    #[test]
    fn a_file_another_user_made_is_refused() {
        // SAFETY: geteuid has no preconditions.
        if unsafe { libc::geteuid() } != 0 {
            eprintln!("skipped: needs root to give a file to another user");
            return;
        }
        let (i, n) = name("owner");
        let path = ring_path(&i, &n);
        let _a = ShmRing::<S>::open(&i, &n, 8).unwrap();
        std::os::unix::fs::chown(&path, Some(65534), Some(65534)).unwrap();
        let e = ShmRing::<S>::open(&i, &n, 8).err().unwrap();
        assert!(e.reason.contains("owned by uid 65534"), "{e}");
        remove_rings(&i);
    }

    #[test]
    fn a_view_reads_what_the_writer_pushes_and_never_creates_a_ring() {
        let (i, n) = name("view");
        let e = RingView::<S>::open(&i, &n, 8).err().unwrap();
        assert!(e.reason.contains("does not exist"), "{e}");
        assert!(!std::path::Path::new(&ring_path(&i, &n)).exists());
        let w = ShmRing::<S>::open(&i, &n, 8).unwrap();
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(ring_path(&i, &n))
            .unwrap()
            .permissions()
            .mode();
        // Created for the owner to read and write and its group to read, whatever the umask;
        // nobody else.
        assert_eq!(mode & 0o777, 0o640, "mode {mode:o}");
        w.push(&s(1));
        let mut v = RingView::<S>::open(&i, &n, 8).unwrap();
        assert_eq!(v.pop(), Pop::Empty);
        w.push(&s(2));
        assert_eq!(v.pop(), Pop::Sample(s(2)));
        let e = RingView::<Other>::open(&i, &n, 8).err().unwrap();
        assert!(e.reason.contains("header word 5"), "{e}");
        let e = RingView::<S>::open(&i, &n, 4).err().unwrap();
        assert!(e.reason.contains("header word 2"), "{e}");
        std::fs::set_permissions(ring_path(&i, &n), std::fs::Permissions::from_mode(0o660))
            .unwrap();
        let e = RingView::<S>::open(&i, &n, 8).err().unwrap();
        assert!(e.reason.contains("writable by others"), "{e}");
        remove_rings(&i);
    }

    #[test]
    fn an_own_ring_left_private_or_world_readable_is_reopened_at_0640() {
        use std::os::unix::fs::PermissionsExt;
        let (i, n) = name("mode");
        let path = ring_path(&i, &n);
        let mut r = ShmRing::<S>::open(&i, &n, 8).unwrap().into_reader();
        let mode = || std::fs::metadata(&path).unwrap().permissions().mode() & 0o777;
        // 0600: what an older Keel made; 0644: readable by everyone.
        for (k, old) in [0o600, 0o644].into_iter().enumerate() {
            std::fs::set_permissions(&path, std::fs::Permissions::from_mode(old)).unwrap();
            let again = ShmRing::<S>::open(&i, &n, 8).unwrap();
            assert_eq!(mode(), 0o640, "from {old:o}");
            again.push(&s(k as u64));
            assert_eq!(
                r.pop(),
                Pop::Sample(s(k as u64)),
                "the same ring, not a new one"
            );
        }
        remove_rings(&i);
    }

    #[test]
    fn a_view_reads_another_users_ring_only_when_shared_with_its_group_alone() {
        // SAFETY: geteuid and getegid have no preconditions.
        let (uid, gid) = unsafe { (libc::geteuid(), libc::getegid()) };
        if uid != 0 {
            eprintln!("skipped: needs root to give a file to another user");
            return;
        }
        let (i, n) = name("group");
        let path = ring_path(&i, &n);
        let w = ShmRing::<S>::open(&i, &n, 8).unwrap();
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o640)).unwrap();
        // Another user's ring, in this process's group: a monitor of the service's group.
        std::os::unix::fs::chown(&path, Some(65534), Some(gid)).unwrap();
        let mut v = RingView::<S>::open(&i, &n, 8).unwrap();
        w.push(&s(3));
        assert_eq!(v.pop(), Pop::Sample(s(3)));
        // Also readable by everyone: not a file the service made.
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o644)).unwrap();
        let e = RingView::<S>::open(&i, &n, 8).err().unwrap();
        assert!(e.reason.contains("owned by uid 65534"), "{e}");
        // Shared with a group this process is not in.
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o640)).unwrap();
        std::os::unix::fs::chown(&path, None, Some(65534)).unwrap();
        let e = RingView::<S>::open(&i, &n, 8).err().unwrap();
        assert!(e.reason.contains("owned by uid 65534"), "{e}");
        remove_rings(&i);
    }

    #[test]
    fn concurrent_writers_lose_nothing_and_never_tear_a_sample() {
        let (i, n) = name("mpmc");
        let mut r = ShmRing::<S>::open(&i, &n, 4096).unwrap().into_reader();
        let writers: Vec<_> = (0..3u64)
            .map(|w| {
                let (i, n) = (i.clone(), n.clone());
                std::thread::spawn(move || {
                    let ring = ShmRing::<S>::open(&i, &n, 4096).unwrap();
                    for k in 0..1000 {
                        ring.push(&s(w * 1_000_000 + k));
                    }
                })
            })
            .collect();
        let mut got = Vec::new();
        while got.len() < 3000 {
            match r.pop() {
                Pop::Sample(x) => {
                    assert_eq!(x, s(x.a), "torn sample");
                    got.push(x.a);
                }
                Pop::Empty => std::thread::yield_now(),
                Pop::Lost(k) => panic!("lost {k}"),
            }
        }
        for w in writers {
            w.join().unwrap();
        }
        for w in 0..3u64 {
            let mine: Vec<u64> = got.iter().copied().filter(|a| a / 1_000_000 == w).collect();
            assert_eq!(
                mine,
                (0..1000).map(|k| w * 1_000_000 + k).collect::<Vec<_>>(),
                "writer {w} out of order"
            );
        }
        remove_rings(&i);
    }
}
