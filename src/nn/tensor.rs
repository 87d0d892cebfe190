//! Tensor handles: ranges of a graph's f32 arena ([`T`]) and u32 arena ([`U`]).

/// An f32 tensor: a range of the graph's arena.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct T {
    pub offset: usize,
    pub len: usize,
}

impl T {
    /// One past the tensor's last value.
    pub fn end(&self) -> usize {
        self.offset + self.len
    }

    /// Whether the two ranges share a value.
    pub fn overlaps(&self, other: &T) -> bool {
        self.offset < other.end() && other.offset < self.end()
    }
}

/// A u32 tensor (arg-max indices): a range of the graph's u32 arena.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct U {
    pub offset: usize,
    pub len: usize,
}

impl U {
    /// Whether the two ranges share a value.
    pub fn overlaps(&self, other: &U) -> bool {
        self.offset < other.offset + other.len && other.offset < self.offset + self.len
    }
}
