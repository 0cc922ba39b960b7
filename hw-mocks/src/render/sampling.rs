//! Where each pixel's samples fall: correlated multi-jittered sampling (Kensler 2013), one sample
//! per stratum and per sub-row and sub-column, the pattern hashed per pixel.

/// Offset (du, dv) from the centre of pixel (u, v) of its sample s = j·n + i (0..n²).
///
/// Correlated multi-jittered sampling (Kensler 2013): sample (i, j) lies in stratum
/// [i/n, (i+1)/n] × [j/n, (j+1)/n] of the pixel, each of the n² sub-columns and sub-rows of width
/// 1/n² holds exactly one sample, and the pattern is shuffled and jittered by a hash of (u, v).
/// A fixed grid would bias every edge parallel to a lattice direction (an axis-aligned edge by
/// up to 1/(2n) px, 0.125 px at 4×4); the per-pixel pattern turns that into zero-mean noise.
/// The renderer takes all of a pixel's at once ([`pixel_offsets`]); this one-sample form is the
/// definition that is tested against.
#[cfg(test)]
pub(super) fn sample_offset(u: usize, v: usize, s: usize, n: usize) -> (f64, f64) {
    let nf = n as f64;
    let (i, j) = (s % n, s / n);
    let p = pixel_hash(u as u32, v as u32);
    let (nn, s32) = (n as u32, s as u32);
    let sx = permute(i as u32, nn, p.wrapping_mul(0xa511_e9b3)) as f64;
    let sy = permute(j as u32, nn, p.wrapping_mul(0x63d8_3595)) as f64;
    let jx = rand_unit(s32, p.wrapping_mul(0xa399_d265));
    let jy = rand_unit(s32, p.wrapping_mul(0x711a_d6a5));
    let inv = 1.0 / nf;
    (
        -0.5 + (i as f64 + (sy + jx) * inv) * inv,
        -0.5 + (j as f64 + (sx + jy) * inv) * inv,
    )
}

/// All n² offsets of pixel (u, v) at once, `out[s]` = [`sample_offset`]`(u, v, s, n)` exactly:
/// the pixel's hash and its 2n row and column permutations are computed once instead of once
/// per sample (the renderer's edge pixels spend most of their time here).
#[inline]
pub(super) fn pixel_offsets(u: usize, v: usize, n: usize, out: &mut [(f64, f64)]) {
    debug_assert!(out.len() >= n * n && n <= MAX_N);
    let inv = 1.0 / n as f64;
    let p = pixel_hash(u as u32, v as u32);
    let nn = n as u32;
    let (px, py) = (p.wrapping_mul(0xa511_e9b3), p.wrapping_mul(0x63d8_3595));
    let (pjx, pjy) = (p.wrapping_mul(0xa399_d265), p.wrapping_mul(0x711a_d6a5));
    let mut sx = [0f64; MAX_N];
    let mut sy = [0f64; MAX_N];
    for k in 0..n {
        sx[k] = permute(k as u32, nn, px) as f64;
        sy[k] = permute(k as u32, nn, py) as f64;
    }
    for j in 0..n {
        for i in 0..n {
            let s = j * n + i;
            let jx = rand_unit(s as u32, pjx);
            let jy = rand_unit(s as u32, pjy);
            out[s] = (
                -0.5 + (i as f64 + (sy[j] + jx) * inv) * inv,
                -0.5 + (j as f64 + (sx[i] + jy) * inv) * inv,
            );
        }
    }
}

/// The largest supersampling the renderer accepts (samples per pixel side).
pub(super) const MAX_N: usize = 16;

/// A 32-bit hash of a pixel position (the per-pixel pattern seed).
fn pixel_hash(u: u32, v: u32) -> u32 {
    let mut h = u.wrapping_mul(0x9E37_79B1) ^ v.wrapping_mul(0x85EB_CA77).rotate_left(13);
    h ^= h >> 16;
    h = h.wrapping_mul(0x7FEB_352D);
    h ^= h >> 15;
    h = h.wrapping_mul(0x846C_A68B);
    h ^ (h >> 16)
}

/// Kensler's hashed permutation of 0..l (cycle walking), index i, pattern p.
fn permute(mut i: u32, l: u32, p: u32) -> u32 {
    if l <= 1 {
        return 0;
    }
    let mut w = l - 1;
    w |= w >> 1;
    w |= w >> 2;
    w |= w >> 4;
    w |= w >> 8;
    w |= w >> 16;
    loop {
        i ^= p;
        i = i.wrapping_mul(0xe170_893d);
        i ^= p >> 16;
        i ^= (i & w) >> 4;
        i ^= p >> 8;
        i = i.wrapping_mul(0x0929_eb3f);
        i ^= p >> 23;
        i ^= (i & w) >> 1;
        i = i.wrapping_mul(1 | (p >> 27));
        i = i.wrapping_mul(0x6935_fa69);
        i ^= (i & w) >> 11;
        i = i.wrapping_mul(0x74dc_b303);
        i ^= (i & w) >> 2;
        i = i.wrapping_mul(0x9e50_1cc3);
        i ^= (i & w) >> 2;
        i = i.wrapping_mul(0xc860_a3df);
        i &= w;
        i ^= i >> 5;
        if i < l {
            return (i.wrapping_add(p)) % l;
        }
    }
}

/// Kensler's hashed uniform number in [0, 1) for index i, pattern p.
fn rand_unit(mut i: u32, p: u32) -> f64 {
    i ^= p;
    i ^= i >> 17;
    i ^= i >> 10;
    i = i.wrapping_mul(0xb365_34e5);
    i ^= i >> 12;
    i ^= i >> 21;
    i = i.wrapping_mul(0x93fc_4795);
    i ^= 0xdf6e_307f;
    i ^= i >> 17;
    i = i.wrapping_mul(1 | (p >> 18));
    i as f64 / 4_294_967_296.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn samples_are_stratified_and_n_rooks() {
        for n in 1..=6 {
            let offs: Vec<_> = (0..n * n).map(|s| sample_offset(3 * n, 7, s, n)).collect();
            let mut cols: Vec<usize> = Vec::new();
            let mut rows: Vec<usize> = Vec::new();
            for (s, &(du, dv)) in offs.iter().enumerate() {
                let (i, j) = (s % n, s / n);
                // In its own stratum of the pixel [−½, ½]².
                assert!(du + 0.5 > i as f64 / n as f64 && du + 0.5 < (i + 1) as f64 / n as f64);
                assert!(dv + 0.5 > j as f64 / n as f64 && dv + 0.5 < (j + 1) as f64 / n as f64);
                cols.push(((du + 0.5) * (n * n) as f64) as usize);
                rows.push(((dv + 0.5) * (n * n) as f64) as usize);
            }
            cols.sort_unstable();
            rows.sort_unstable();
            let all: Vec<usize> = (0..n * n).collect();
            assert_eq!(cols, all, "n = {n}");
            assert_eq!(rows, all, "n = {n}");
        }
        // The whole-pixel pattern is the per-sample one, bit for bit.
        for n in 1..=6 {
            let mut all = [(0.0, 0.0); 36];
            for (u, v) in [(0, 0), (5, 9), (1279, 719)] {
                pixel_offsets(u, v, n, &mut all);
                for (s, o) in all[..n * n].iter().enumerate() {
                    assert_eq!(*o, sample_offset(u, v, s, n), "n {n} ({u}, {v}) s {s}");
                }
            }
        }
        // The pattern changes from pixel to pixel.
        assert_ne!(sample_offset(0, 0, 0, 4), sample_offset(1, 0, 0, 4));
        assert_ne!(sample_offset(0, 0, 0, 4), sample_offset(0, 1, 0, 4));
    }
}
