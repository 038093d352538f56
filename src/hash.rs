//! FNV-1a (64 bit), the crate's one content hash: cache keys and the shader
//! cache's checksum. Stable across runs and machines; not cryptographic.

/// FNV-1a's starting value.
pub const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;

/// Continues the FNV-1a hash `h` over `bytes` (start with [`FNV_OFFSET`]).
pub fn fnv1a(bytes: &[u8], h: u64) -> u64 {
    bytes.iter().fold(h, |h, b| (h ^ *b as u64).wrapping_mul(0x0100_0000_01b3))
}

#[cfg(test)]
mod tests {
    #[test]
    fn matches_the_published_test_vectors() {
        // FNV-1a 64 of "" and "a" (the reference values of the algorithm's authors)
        let (empty, a) = (super::fnv1a(b"", super::FNV_OFFSET), super::fnv1a(b"a", super::FNV_OFFSET));
        println!("fnv1a(\"\") = {empty:#018x}, fnv1a(\"a\") = {a:#018x} (exact)");
        assert_eq!(empty, 0xcbf2_9ce4_8422_2325);
        assert_eq!(a, 0xaf63_dc4c_8601_ec8c);
    }
}
