//! Row filters: a bitset of allowed rows. The service builds one per query from excluded ids,
//! payload values, required predicates and tombstones; the index only asks "is row r allowed?".

/// A bitset over rows `0..len`; a set bit means the row may be returned.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RowFilter {
    words: Vec<u64>,
    len: usize,
    allowed: usize,
}

impl RowFilter {
    /// Every row of `0..n` allowed.
    pub fn all(n: usize) -> Self {
        let mut words = vec![u64::MAX; n.div_ceil(64)];
        if !n.is_multiple_of(64) {
            if let Some(last) = words.last_mut() {
                *last = (1u64 << (n % 64)) - 1;
            }
        }
        RowFilter {
            words,
            len: n,
            allowed: n,
        }
    }

    /// No row of `0..n` allowed (build allow-lists with [`RowFilter::allow`]).
    pub fn none(n: usize) -> Self {
        RowFilter {
            words: vec![0; n.div_ceil(64)],
            len: n,
            allowed: 0,
        }
    }

    /// Forbid `row`; rows beyond `len` are ignored (they are never allowed anyway).
    pub fn deny(&mut self, row: u32) {
        let r = row as usize;
        if r < self.len {
            let (w, b) = (r / 64, 1u64 << (r % 64));
            if self.words[w] & b != 0 {
                self.words[w] &= !b;
                self.allowed -= 1;
            }
        }
    }

    /// Permit `row`; rows beyond `len` are ignored.
    pub fn allow(&mut self, row: u32) {
        let r = row as usize;
        if r < self.len {
            let (w, b) = (r / 64, 1u64 << (r % 64));
            if self.words[w] & b == 0 {
                self.words[w] |= b;
                self.allowed += 1;
            }
        }
    }

    /// Whether `row` may be returned. Rows outside the filter's range are not allowed.
    #[inline]
    pub fn contains(&self, row: u32) -> bool {
        let r = row as usize;
        r < self.len && self.words[r / 64] & (1u64 << (r % 64)) != 0
    }

    /// Number of allowed rows (kept up to date incrementally: O(1)).
    pub fn count(&self) -> usize {
        self.allowed
    }

    /// Number of rows the filter covers.
    pub fn len(&self) -> usize {
        self.len
    }

    /// True when the filter covers no rows.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Keep only the rows `other` allows too (rows beyond `other`'s range are dropped).
    pub fn intersect_with(&mut self, other: &RowFilter) {
        for (i, w) in self.words.iter_mut().enumerate() {
            *w &= other.words.get(i).copied().unwrap_or(0);
        }
        self.recount();
    }

    /// Also allow the rows `other` allows (within this filter's range).
    pub fn union_with(&mut self, other: &RowFilter) {
        for (i, w) in self.words.iter_mut().enumerate() {
            *w |= other.words.get(i).copied().unwrap_or(0);
        }
        self.mask_tail();
        self.recount();
    }

    /// The rows of `0..len` this filter does not allow.
    pub fn complement(&self) -> RowFilter {
        let mut f = RowFilter {
            words: self.words.iter().map(|w| !w).collect(),
            len: self.len,
            allowed: 0,
        };
        f.mask_tail();
        f.recount();
        f
    }

    fn mask_tail(&mut self) {
        if !self.len.is_multiple_of(64) {
            if let Some(last) = self.words.last_mut() {
                *last &= (1u64 << (self.len % 64)) - 1;
            }
        }
    }

    fn recount(&mut self) {
        self.allowed = self.words.iter().map(|w| w.count_ones() as usize).sum();
    }

    /// Allowed rows in increasing order (word-at-a-time, so sparse filters iterate fast).
    pub fn iter(&self) -> impl Iterator<Item = u32> + '_ {
        self.words.iter().enumerate().flat_map(|(wi, &w)| {
            let mut bits = w;
            std::iter::from_fn(move || {
                if bits == 0 {
                    return None;
                }
                let t = bits.trailing_zeros();
                bits &= bits - 1;
                Some((wi * 64) as u32 + t)
            })
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn all_deny_allow_count_iter() {
        let mut f = RowFilter::all(130);
        assert_eq!(f.count(), 130);
        assert!(f.contains(129));
        assert!(!f.contains(130));
        f.deny(5);
        f.deny(5);
        f.deny(1000);
        assert_eq!(f.count(), 129);
        assert!(!f.contains(5));
        f.allow(5);
        assert_eq!(f.count(), 130);
        let mut g = RowFilter::none(200);
        g.allow(3);
        g.allow(64);
        g.allow(199);
        assert_eq!(g.iter().collect::<Vec<_>>(), vec![3, 64, 199]);
        assert_eq!(g.count(), 3);
        assert_eq!(RowFilter::all(130).iter().count(), 130);
    }

    #[test]
    fn intersect_union_complement() {
        let mut a = RowFilter::none(130);
        let mut b = RowFilter::none(130);
        for r in [1, 64, 129] {
            a.allow(r);
        }
        for r in [64, 100] {
            b.allow(r);
        }
        let mut i = a.clone();
        i.intersect_with(&b);
        assert_eq!(i.iter().collect::<Vec<_>>(), vec![64]);
        assert_eq!(i.count(), 1);
        let mut u = a.clone();
        u.union_with(&b);
        assert_eq!(u.iter().collect::<Vec<_>>(), vec![1, 64, 100, 129]);
        assert_eq!(u.count(), 4);
        let c = a.complement();
        assert_eq!(c.count(), 127);
        assert!(!c.contains(1) && c.contains(0) && !c.contains(130));
        assert_eq!(c.iter().last(), Some(128));
    }
}
