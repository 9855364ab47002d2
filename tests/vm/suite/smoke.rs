//! Smoke cases proving the vcan environment is real: SocketCAN frames, ENODEV, /dev/shm.

use std::time::Duration;

use socketcan::{CanFrame, CanSocket, EmbeddedFrame, Id, Socket, StandardId};
use tests::vm::suite::CaseResult;

const READ_TIMEOUT: Duration = Duration::from_secs(2);

fn frame(id: u16, data: &[u8]) -> Result<CanFrame, Box<dyn std::error::Error>> {
    let id = StandardId::new(id).ok_or("bad standard id")?;
    Ok(CanFrame::new(id, data).ok_or("bad frame")?)
}

fn drain(sock: &CanSocket) {
    while sock.read_frame_timeout(Duration::from_millis(1)).is_ok() {}
}

/// Two raw sockets on vcan0: a frame written on one is read on the other.
pub fn vcan0_two_sockets_loopback() -> CaseResult {
    let tx = CanSocket::open("vcan0")?;
    let rx = CanSocket::open("vcan0")?;
    drain(&rx);
    let data = [0xde, 0xad, 0xbe, 0xef, 1, 2, 3, 4];
    tx.write_frame(&frame(0x123, &data)?)?;
    let got = rx
        .read_frame_timeout(READ_TIMEOUT)
        .map_err(|e| format!("no frame on the second vcan0 socket within {READ_TIMEOUT:?}: {e}"))?;
    let want_id = Id::Standard(StandardId::new(0x123).ok_or("id")?);
    if got.id() != want_id || got.data() != data {
        return Err(format!(
            "got id {:?} data {:02x?}, want {want_id:?} {data:02x?}",
            got.id(),
            got.data()
        )
        .into());
    }
    // Default CAN_RAW options: the sender does not see its own frame.
    if let Ok(own) = tx.read_frame_timeout(Duration::from_millis(100)) {
        return Err(format!("sender received its own frame {own:?}").into());
    }
    Ok(())
}

/// A frame on vcan1 is not seen on vcan0 (two independent buses).
pub fn vcan1_is_isolated_from_vcan0() -> CaseResult {
    let on0 = CanSocket::open("vcan0")?;
    let tx1 = CanSocket::open("vcan1")?;
    let rx1 = CanSocket::open("vcan1")?;
    drain(&on0);
    drain(&rx1);
    tx1.write_frame(&frame(0x42, &[7])?)?;
    rx1.read_frame_timeout(READ_TIMEOUT)
        .map_err(|e| format!("no frame on vcan1: {e}"))?;
    if let Ok(f) = on0.read_frame_timeout(Duration::from_millis(200)) {
        return Err(format!("vcan0 received a vcan1 frame: {f:?}").into());
    }
    Ok(())
}

/// Opening an interface that does not exist fails with ENODEV.
pub fn missing_interface_is_enodev() -> CaseResult {
    match CanSocket::open("vcan9") {
        Ok(_) => Err("opening vcan9 succeeded; it must not exist".into()),
        Err(e) if e.raw_os_error() == Some(libc::ENODEV) => Ok(()),
        Err(e) => Err(format!("opening vcan9 failed with {e:?}, want ENODEV").into()),
    }
}

/// /dev/shm is a tmpfs where POSIX shared memory (what iceoryx2 uses) can be
/// created, sized and mapped twice coherently.
pub fn dev_shm_is_tmpfs_and_mmapable() -> CaseResult {
    let mounts = std::fs::read_to_string("/proc/mounts")?;
    let shm = mounts
        .lines()
        .find(|l| l.split_whitespace().nth(1) == Some("/dev/shm"))
        .ok_or("/dev/shm is not a mount point")?;
    if shm.split_whitespace().nth(2) != Some("tmpfs") {
        return Err(format!("/dev/shm is not tmpfs: {shm}").into());
    }
    let name = format!("/gantry-vcan-suite-{}", std::process::id());
    let cname = std::ffi::CString::new(name.clone())?;
    const LEN: usize = 1 << 16;
    // SAFETY: plain libc calls on a fresh object; every result is checked and
    // the mappings are only used within their LEN bytes, then unmapped.
    unsafe {
        let fd = libc::shm_open(
            cname.as_ptr(),
            libc::O_CREAT | libc::O_EXCL | libc::O_RDWR,
            0o600,
        );
        if fd < 0 {
            return Err(format!("shm_open {name}: {}", std::io::Error::last_os_error()).into());
        }
        let result = (|| -> CaseResult {
            if libc::ftruncate(fd, LEN as libc::off_t) != 0 {
                return Err(format!("ftruncate: {}", std::io::Error::last_os_error()).into());
            }
            let map = |prot| libc::mmap(std::ptr::null_mut(), LEN, prot, libc::MAP_SHARED, fd, 0);
            let a = map(libc::PROT_READ | libc::PROT_WRITE);
            let b = map(libc::PROT_READ);
            if a == libc::MAP_FAILED || b == libc::MAP_FAILED {
                return Err(format!("mmap: {}", std::io::Error::last_os_error()).into());
            }
            let wa = std::slice::from_raw_parts_mut(a.cast::<u8>(), LEN);
            for (i, byte) in wa.iter_mut().enumerate() {
                *byte = (i % 251) as u8;
            }
            let rb = std::slice::from_raw_parts(b.cast::<u8>(), LEN);
            let ok = rb.iter().enumerate().all(|(i, &v)| v == (i % 251) as u8);
            libc::munmap(a, LEN);
            libc::munmap(b, LEN);
            if !ok {
                return Err("second mapping does not see the first one's writes".into());
            }
            let path = format!("/dev/shm{name}");
            let meta = std::fs::metadata(&path).map_err(|e| format!("{path}: {e}"))?;
            if meta.len() != LEN as u64 {
                return Err(format!("{path} has {} bytes, want {LEN}", meta.len()).into());
            }
            Ok(())
        })();
        libc::close(fd);
        libc::shm_unlink(cname.as_ptr());
        result
    }
}
