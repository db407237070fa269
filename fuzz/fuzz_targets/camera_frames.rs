//! The camera's LVSF datagrams as the companion receives them (`mavwire::lvsf::Reassembler`, then
//! the frame's pixels as an image, as `companion::camera` does): arbitrary datagrams, and the
//! fragments of a valid frame of fuzzed size and header, reordered, dropped and duplicated.
#![no_main]

use image::GrayImage;
use libfuzzer_sys::fuzz_target;
use mavwire::lvsf::{encode, FrameMeta, PixelFormat, Pushed, Reassembler};

/// Takes the newest frame as the companion's camera does.
fn take(reassembler: &mut Reassembler) {
    if let Some(frame) = reassembler.take_latest() {
        let image = GrayImage::from_raw(
            u32::from(frame.meta.width_px),
            u32::from(frame.meta.height_px),
            frame.pixels,
        );
        assert!(image.is_some(), "a completed frame has exactly its pixels");
    }
}

fuzz_target!(|data: &[u8]| {
    let mut reassembler = Reassembler::default();
    let Some((&mode, rest)) = data.split_first() else {
        return;
    };
    if mode & 1 == 0 {
        // Arbitrary datagrams, each a length byte pair and its bytes.
        let mut rest = rest;
        while let [hi, lo, tail @ ..] = rest {
            let n = usize::from(u16::from_be_bytes([*hi, *lo])).min(tail.len());
            let (datagram, next) = tail.split_at(n);
            if let Pushed::Completed(_) = reassembler.push(datagram) {
                take(&mut reassembler);
            }
            rest = next;
        }
        take(&mut reassembler);
        return;
    }
    // A valid frame: 12 header bytes, then the order of its fragments.
    let [w, h, frag_hi, frag_lo, s0, s1, s2, s3, t0, t1, t2, t3, order @ ..] = rest else {
        return;
    };
    let meta = FrameMeta {
        pixel_format: PixelFormat::Gray8,
        width_px: u16::from(*w).max(1) * 4,
        height_px: u16::from(*h).max(1) * 3,
        sequence: u32::from_le_bytes([*s0, *s1, *s2, *s3]),
        timestamp_us: u64::from(u32::from_le_bytes([*t0, *t1, *t2, *t3])),
    };
    let pixels: Vec<u8> = (0..meta.frame_bytes()).map(|i| i as u8).collect();
    let fragment_bytes = usize::from(u16::from_be_bytes([*frag_hi, *frag_lo]));
    let Ok(mut fragments) = encode(&meta, &pixels, fragment_bytes) else {
        return;
    };
    let mut all = Vec::new();
    let mut datagram = Vec::new();
    while fragments.next_into(&mut datagram) {
        all.push(datagram.clone());
    }
    // Each order byte sends fragment (byte % count), truncated if the byte's top bit is set.
    for &o in order.iter().take(4 * all.len() + 8) {
        let d = &all[usize::from(o) % all.len()];
        let d = if o & 0x80 != 0 { &d[..d.len() / 2] } else { &d[..] };
        if let Pushed::Completed(_) = reassembler.push(d) {
            take(&mut reassembler);
        }
    }
    take(&mut reassembler);
});
