//! UDP datagrams many at a time: a burst sent, or what a socket holds read, in one system call
//! (`sendmmsg` and `recvmmsg` on Linux; one call a datagram elsewhere). A DCA1000 sends ~11,000
//! packets a second a radar, and on a two-core gateway each system call is time the model
//! does not get.

use std::io;
use std::net::{SocketAddr, UdpSocket};

/// Datagrams a batch reads at most in one call.
pub const BATCH: usize = 32;

/// Sends every datagram of `datagrams` to `to` from `socket`, in as few calls as the system
/// allows (blocking while the socket's send buffer is full). On an error, some of them may
/// have been sent.
pub fn send_all(
    socket: &UdpSocket,
    to: SocketAddr,
    datagrams: &[impl AsRef<[u8]>],
) -> io::Result<()> {
    #[cfg(target_os = "linux")]
    {
        linux::send_all(socket, to, datagrams)
    }
    #[cfg(not(target_os = "linux"))]
    {
        for datagram in datagrams {
            socket.send_to(datagram.as_ref(), to)?;
        }
        Ok(())
    }
}

/// Datagrams read from a socket a batch at a time and handed out one by one, each at most the
/// batch's capacity long (on Linux a longer one is cut to it, as `recv_from` cuts a datagram
/// to its buffer there).
pub struct DatagramBatch {
    capacity: usize,
    /// [`BATCH`] buffers of `capacity` bytes, back to back.
    buffers: Vec<u8>,
    /// Each read datagram's length and sender.
    received: Vec<(usize, SocketAddr)>,
    /// The next datagram to hand out.
    next: usize,
}

impl std::fmt::Debug for DatagramBatch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DatagramBatch")
            .field("capacity", &self.capacity)
            .field("waiting", &(self.received.len() - self.next))
            .finish_non_exhaustive()
    }
}

impl DatagramBatch {
    /// A batch of datagrams of at most `capacity` bytes each. Panics when `capacity` is 0.
    pub fn new(capacity: usize) -> Self {
        assert!(capacity > 0, "a datagram batch of no bytes");
        Self {
            capacity,
            buffers: vec![0; capacity * BATCH],
            received: Vec::with_capacity(BATCH),
            next: 0,
        }
    }

    /// The next datagram and its sender: one already read, else those `socket` holds now
    /// (up to [`BATCH`]). `Ok(None)` when none was left and the socket had none: a
    /// non-blocking one was empty, a blocking one's read timeout passed.
    pub fn next(&mut self, socket: &UdpSocket) -> io::Result<Option<(&[u8], SocketAddr)>> {
        if self.next == self.received.len() {
            self.received.clear();
            self.next = 0;
            match self.read(socket) {
                Ok(()) => {}
                Err(e)
                    if matches!(
                        e.kind(),
                        io::ErrorKind::WouldBlock
                            | io::ErrorKind::TimedOut
                            | io::ErrorKind::Interrupted
                    ) =>
                {
                    return Ok(None)
                }
                Err(e) => return Err(e),
            }
        }
        let Some(&(len, from)) = self.received.get(self.next) else {
            return Ok(None);
        };
        let start = self.next * self.capacity;
        self.next += 1;
        Ok(Some((&self.buffers[start..start + len], from)))
    }

    /// Reads what `socket` holds into the buffers.
    fn read(&mut self, socket: &UdpSocket) -> io::Result<()> {
        #[cfg(target_os = "linux")]
        {
            linux::receive(socket, &mut self.buffers, self.capacity, &mut self.received)
        }
        #[cfg(not(target_os = "linux"))]
        {
            let (len, from) = socket.recv_from(&mut self.buffers[..self.capacity])?;
            self.received.push((len, from));
            Ok(())
        }
    }
}

#[cfg(target_os = "linux")]
mod linux {
    use std::io;
    use std::net::{SocketAddr, UdpSocket};
    use std::os::fd::AsRawFd;

    use socket2::{SockAddr, SockAddrStorage};

    use super::BATCH;

    /// An empty message header.
    fn empty_header() -> libc::mmsghdr {
        // SAFETY: mmsghdr is plain data (pointers, lengths and flags); all zeros is a valid
        // header of no name, no buffers and no control data.
        unsafe { std::mem::zeroed() }
    }

    /// `sendmmsg` of every datagram (each with its own header naming `to`), repeated until
    /// the kernel took them all.
    pub(super) fn send_all(
        socket: &UdpSocket,
        to: SocketAddr,
        datagrams: &[impl AsRef<[u8]>],
    ) -> io::Result<()> {
        let to = SockAddr::from(to);
        for burst in datagrams.chunks(BATCH) {
            let mut iovecs = [libc::iovec {
                iov_base: std::ptr::null_mut(),
                iov_len: 0,
            }; BATCH];
            let mut headers = [empty_header(); BATCH];
            for ((datagram, iov), h) in burst.iter().zip(&mut iovecs).zip(&mut headers) {
                let datagram = datagram.as_ref();
                *iov = libc::iovec {
                    iov_base: datagram.as_ptr() as *mut libc::c_void,
                    iov_len: datagram.len(),
                };
                h.msg_hdr.msg_name = to.as_ptr() as *mut libc::c_void;
                h.msg_hdr.msg_namelen = to.len();
                h.msg_hdr.msg_iov = iov;
                h.msg_hdr.msg_iovlen = 1;
            }
            let mut sent = 0;
            while sent < burst.len() {
                let rest = &mut headers[sent..burst.len()];
                // SAFETY: each of the `rest.len()` headers points at `to` and at one iovec of
                // a datagram of `burst`, all alive for the call, and at no control data; the
                // kernel only writes their msg_len.
                let n = unsafe {
                    libc::sendmmsg(socket.as_raw_fd(), rest.as_mut_ptr(), rest.len() as _, 0)
                };
                if n < 0 {
                    let e = io::Error::last_os_error();
                    if e.kind() == io::ErrorKind::Interrupted {
                        continue;
                    }
                    return Err(e);
                }
                sent += n as usize;
            }
        }
        Ok(())
    }

    /// `recvmmsg` of up to [`BATCH`] datagrams into `buffers` ([`BATCH`] of `capacity` bytes
    /// each), their lengths and senders pushed onto `received` (a datagram from an address
    /// that is neither IPv4 nor IPv6 is dropped); an error when none was read.
    pub(super) fn receive(
        socket: &UdpSocket,
        buffers: &mut [u8],
        capacity: usize,
        received: &mut Vec<(usize, SocketAddr)>,
    ) -> io::Result<()> {
        let mut names: [SockAddrStorage; BATCH] =
            std::array::from_fn(|_| SockAddrStorage::zeroed());
        let mut iovecs = [libc::iovec {
            iov_base: std::ptr::null_mut(),
            iov_len: 0,
        }; BATCH];
        let mut headers = [empty_header(); BATCH];
        for (((buffer, iov), h), name) in buffers
            .chunks_exact_mut(capacity)
            .zip(&mut iovecs)
            .zip(&mut headers)
            .zip(&mut names)
        {
            *iov = libc::iovec {
                iov_base: buffer.as_mut_ptr() as *mut libc::c_void,
                iov_len: capacity,
            };
            h.msg_hdr.msg_name = name as *mut SockAddrStorage as *mut libc::c_void;
            h.msg_hdr.msg_namelen = name.size_of();
            h.msg_hdr.msg_iov = iov;
            h.msg_hdr.msg_iovlen = 1;
        }
        let n = loop {
            // SAFETY: each header points at its own address storage (msg_namelen its size) and
            // at one iovec of a distinct `capacity`-byte buffer, all alive and writable for
            // the call; no control data. No timeout: the socket's own blocking mode and read
            // timeout apply, to the first datagram only (MSG_WAITFORONE).
            let n = unsafe {
                libc::recvmmsg(
                    socket.as_raw_fd(),
                    headers.as_mut_ptr(),
                    headers.len() as _,
                    libc::MSG_WAITFORONE as _,
                    std::ptr::null_mut(),
                )
            };
            if n >= 0 {
                break n as usize;
            }
            let e = io::Error::last_os_error();
            if e.kind() != io::ErrorKind::Interrupted {
                return Err(e);
            }
        };
        for (h, name) in headers.iter().zip(&mut names).take(n) {
            let storage = std::mem::replace(name, SockAddrStorage::zeroed());
            // SAFETY: the kernel wrote the sender's address, msg_namelen bytes of it, into the
            // storage.
            let from = unsafe { SockAddr::new(storage, h.msg_hdr.msg_namelen) }.as_socket();
            if let Some(from) = from {
                received.push(((h.msg_len as usize).min(capacity), from));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A burst of more than a batch sent on `local` (an address to bind) comes back whole, in
    /// order, each datagram cut to the batch's capacity, with its sender's address.
    fn round_trip(local: &str) {
        let receiver = UdpSocket::bind(local).unwrap();
        receiver
            .set_read_timeout(Some(std::time::Duration::from_secs(5)))
            .unwrap();
        let sender = UdpSocket::bind(local).unwrap();
        let datagrams: Vec<Vec<u8>> = (0..BATCH + 7).map(|i| vec![i as u8; 10 + i]).collect();
        send_all(&sender, receiver.local_addr().unwrap(), &datagrams).unwrap();
        let mut batch = DatagramBatch::new(20);
        for d in &datagrams {
            let (got, from) = batch.next(&receiver).unwrap().expect("a datagram");
            assert_eq!(from, sender.local_addr().unwrap());
            assert_eq!(got, &d[..d.len().min(20)]);
        }
        receiver.set_nonblocking(true).unwrap();
        assert!(batch.next(&receiver).unwrap().is_none());
    }

    #[test]
    fn a_burst_sent_is_read_back_in_order_and_cut_to_capacity() {
        round_trip("127.0.0.1:0");
        // IPv6 senders too, where the host has an IPv6 loopback.
        if UdpSocket::bind("[::1]:0").is_ok() {
            round_trip("[::1]:0");
        }
    }
}
