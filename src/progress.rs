//! How long work reports progress without printing: the library calls a [`Progress`] it is
//! handed; the command line draws it (a bar on a terminal, a line per chunk with rate and ETA in
//! logs), tests and bindings pass [`Silent`].

/// A sink for progress of one piece of work.
pub trait Progress: Sync {
    /// `total` units of `what` are about to be done.
    fn start(&self, _total: u64, _what: &str) {}
    /// `n` more units are done.
    fn advance(&self, _n: u64) {}
    /// The work is over (done or abandoned).
    fn finish(&self) {}
}

/// Progress that goes nowhere.
#[derive(Debug, Clone, Copy, Default)]
pub struct Silent;

impl Progress for Silent {}
