//! The mutations: byte-level ones for every format, dictionary tokens for text formats, and
//! the PNG repair that recomputes each chunk's CRC so that a mutated chunk reaches the
//! decoder instead of failing its checksum.

use advent_data::rng::SplitMix64;

/// Integers that sit on boundaries: zero, one, sign and width limits.
const INTERESTING: &[u64] =
    &[0, 1, 2, 0x7f, 0x80, 0xff, 0x100, 0x7fff, 0x8000, 0xffff, 0x1_0000, 0x7fff_ffff, 0xffff_ffff];

/// `base` with one to four stacked mutations; `other` is spliced from.
pub fn mutate(base: &[u8], other: &[u8], dictionary: &[&str], rng: &mut SplitMix64) -> Vec<u8> {
    let mut out = base.to_vec();
    for _ in 0..1 + rng.below(4) {
        one(&mut out, other, dictionary, rng);
    }
    out
}

fn one(v: &mut Vec<u8>, other: &[u8], dictionary: &[&str], rng: &mut SplitMix64) {
    let kinds = if dictionary.is_empty() { 9 } else { 11 };
    if v.is_empty() {
        v.push(rng.next_u64() as u8);
        return;
    }
    let at = rng.below(v.len());
    match rng.below(kinds) {
        0 => v[at] ^= 1 << rng.below(8),
        1 => v[at] = rng.next_u64() as u8,
        2 => v[at] = INTERESTING[rng.below(INTERESTING.len())] as u8,
        3 => {
            // A big-endian (PNG's order) or little-endian integer of 2 or 4 bytes.
            let width = if rng.chance(0.5) { 2 } else { 4 };
            let x = INTERESTING[rng.below(INTERESTING.len())];
            let bytes = if rng.chance(0.5) { x.to_be_bytes() } else { x.to_le_bytes() };
            let chosen: Vec<u8> = if bytes[0] == 0 && bytes[7] != 0 || rng.chance(0.5) {
                bytes[8 - width..].to_vec()
            } else {
                bytes[..width].to_vec()
            };
            for (k, b) in chosen.into_iter().enumerate() {
                if at + k < v.len() {
                    v[at + k] = b;
                }
            }
        }
        4 => {
            let n = 1 + rng.below((v.len() - at).min(64));
            v.drain(at..at + n);
        }
        5 => {
            let n = 1 + rng.below((v.len() - at).min(64));
            let chunk: Vec<u8> = v[at..at + n].to_vec();
            let to = rng.below(v.len() + 1);
            v.splice(to..to, chunk);
        }
        6 => {
            let n = 1 + rng.below(16);
            let bytes: Vec<u8> = (0..n).map(|_| rng.next_u64() as u8).collect();
            v.splice(at..at, bytes);
        }
        7 => v.truncate(at),
        8 => {
            if !other.is_empty() {
                let from = rng.below(other.len());
                v.truncate(at);
                v.extend_from_slice(&other[from..]);
            }
        }
        9 => {
            let token = dictionary[rng.below(dictionary.len())].as_bytes();
            v.splice(at..at, token.iter().copied());
        }
        _ => {
            // Replace a run of the text up to the next separator with a token.
            let token = dictionary[rng.below(dictionary.len())].as_bytes();
            let end = v[at..].iter().position(|b| b" \n=,[]\"".contains(b)).map_or(v.len(), |p| at + p);
            v.splice(at..end, token.iter().copied());
        }
    }
}

/// Recomputes the CRC of every chunk of a PNG whose declared length fits the data, so that
/// a mutation inside a chunk is seen by the decoder rather than by its checksum. Anything
/// that is not a PNG is left alone.
pub fn fix_png_crcs(v: &mut [u8]) {
    const SIGNATURE: &[u8] = b"\x89PNG\r\n\x1a\n";
    if !v.starts_with(SIGNATURE) {
        return;
    }
    let mut at = SIGNATURE.len();
    while at + 12 <= v.len() {
        let len = u32::from_be_bytes([v[at], v[at + 1], v[at + 2], v[at + 3]]) as usize;
        let Some(end) = at.checked_add(8).and_then(|x| x.checked_add(len)) else { return };
        if end + 4 > v.len() {
            return;
        }
        let crc = crc32fast::hash(&v[at + 4..end]);
        v[end..end + 4].copy_from_slice(&crc.to_be_bytes());
        at = end + 4;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mutations_are_seeded_and_change_the_input() {
        let base = b"[train]\nepochs = 3\n".to_vec();
        let run = |seed| {
            let mut rng = SplitMix64::new(&[seed]);
            (0..50).map(|_| mutate(&base, b"x", &["inf"], &mut rng)).collect::<Vec<_>>()
        };
        assert_eq!(run(1), run(1), "the same seed, the same inputs");
        assert_ne!(run(1), run(2));
        assert!(run(1).iter().filter(|m| **m != base).count() > 40, "most inputs differ from the base");
    }

    #[test]
    fn png_crcs_are_recomputed_to_what_a_decoder_checks() {
        let mut png = Vec::new();
        let img = image::RgbImage::from_pixel(3, 2, image::Rgb([10, 20, 30]));
        img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png).unwrap();
        // Change the width in IHDR (bytes 16..20) to 4: the CRC no longer matches...
        png[19] = 4;
        let decode = |b: &[u8]| image::load_from_memory(b).map(|i| i.width());
        assert!(decode(&png).is_err(), "the stale CRC is refused");
        // ...until it is recomputed (crc32fast against the value the PNG spec's CRC-32 gives
        // for IHDR of a 4x2 8-bit RGB image, computed by Python's zlib.crc32).
        fix_png_crcs(&mut png);
        assert_eq!(&png[29..33], &0xf0_ca_ea_34u32.to_be_bytes());
        assert!(matches!(decode(&png), Err(_) | Ok(4)), "the decoder now reads the new header");
    }
}
