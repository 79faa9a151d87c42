//! Datagram links between a stage and the outside world (autopilot, radio), with one trait so a
//! stage can be given a UDP socket in a process and an in-memory queue in-process.

use std::cell::RefCell;
use std::collections::VecDeque;
use std::io;
use std::net::{SocketAddr, UdpSocket};
use std::rc::Rc;

/// Datagrams that a link accepted earlier and has since learned were not sent (a radio
/// module's transmit status), with their bytes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SendFailures {
    /// Datagrams.
    pub datagrams: u64,
    /// Their bytes.
    pub bytes: u64,
}

/// A datagram link. Receiving never blocks.
pub trait DatagramLink {
    /// Sends one datagram.
    fn send(&mut self, datagram: &[u8]) -> io::Result<()>;
    /// The next received datagram, if any (never blocks).
    fn try_recv(&mut self) -> io::Result<Option<Vec<u8>>>;
    /// The descriptor to wait on for readability, if this link has one.
    fn raw_fd(&self) -> Option<i32> {
        None
    }
    /// The datagrams reported as not sent since the last call (each is reported once). A link
    /// that learns nothing after `send` returned reports none.
    fn take_send_failures(&mut self) -> SendFailures {
        SendFailures::default()
    }
    /// The transport's own counters (framing errors, module reports) for the stage's `Health`:
    /// `out(name, value)` for each.
    fn counters(&self, _out: &mut dyn FnMut(&'static str, u64)) {}
}

/// UDP: bound locally; sends to a fixed peer, or to whoever sent last when no peer is set
/// (PX4 SITL's convention of answering the last sender).
#[derive(Debug)]
pub struct UdpLink {
    socket: UdpSocket,
    peer: Option<SocketAddr>,
    buffer: Vec<u8>,
}

impl UdpLink {
    /// Binds `local` and (optionally) fixes the peer.
    pub fn bind(local: SocketAddr, peer: Option<SocketAddr>) -> io::Result<Self> {
        let socket = UdpSocket::bind(local)?;
        socket.set_nonblocking(true)?;
        Ok(Self { socket, peer, buffer: vec![0; 65_536] })
    }
    /// The bound address.
    pub fn local_addr(&self) -> io::Result<SocketAddr> {
        self.socket.local_addr()
    }
}

impl DatagramLink for UdpLink {
    fn send(&mut self, datagram: &[u8]) -> io::Result<()> {
        match self.peer {
            Some(peer) => self.socket.send_to(datagram, peer).map(|_| ()),
            None => Err(io::Error::new(io::ErrorKind::NotConnected, "no peer yet")),
        }
    }
    fn try_recv(&mut self) -> io::Result<Option<Vec<u8>>> {
        match self.socket.recv_from(&mut self.buffer) {
            Ok((n, from)) => {
                if self.peer.is_none() {
                    self.peer = Some(from);
                }
                Ok(Some(self.buffer[..n].to_vec()))
            }
            Err(e) if e.kind() == io::ErrorKind::WouldBlock => Ok(None),
            Err(e) => Err(e),
        }
    }
    fn raw_fd(&self) -> Option<i32> {
        use std::os::fd::AsRawFd;
        Some(self.socket.as_raw_fd())
    }
}

type Queue = Rc<RefCell<VecDeque<Vec<u8>>>>;

/// One end of an in-memory link (for the in-process host).
#[derive(Debug)]
pub struct MemoryLink {
    outgoing: Queue,
    incoming: Queue,
}

/// Two connected in-memory ends: what one sends the other receives, in order.
pub fn memory_pair() -> (MemoryLink, MemoryLink) {
    let a: Queue = Rc::default();
    let b: Queue = Rc::default();
    (MemoryLink { outgoing: a.clone(), incoming: b.clone() }, MemoryLink { outgoing: b, incoming: a })
}

impl DatagramLink for MemoryLink {
    fn send(&mut self, datagram: &[u8]) -> io::Result<()> {
        self.outgoing.borrow_mut().push_back(datagram.to_vec());
        Ok(())
    }
    fn try_recv(&mut self) -> io::Result<Option<Vec<u8>>> {
        Ok(self.incoming.borrow_mut().pop_front())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn memory_pair_delivers_in_order_both_ways() {
        let (mut a, mut b) = memory_pair();
        a.send(b"1").unwrap();
        a.send(b"2").unwrap();
        b.send(b"x").unwrap();
        assert_eq!(b.try_recv().unwrap().as_deref(), Some(&b"1"[..]));
        assert_eq!(b.try_recv().unwrap().as_deref(), Some(&b"2"[..]));
        assert_eq!(b.try_recv().unwrap(), None);
        assert_eq!(a.try_recv().unwrap().as_deref(), Some(&b"x"[..]));
    }

    #[test]
    fn udp_learns_its_peer_and_answers() {
        let mut server = UdpLink::bind("127.0.0.1:0".parse().unwrap(), None).unwrap();
        let server_addr = server.local_addr().unwrap();
        let mut client = UdpLink::bind("127.0.0.1:0".parse().unwrap(), Some(server_addr)).unwrap();
        assert!(server.send(b"too early").is_err());
        client.send(b"hello").unwrap();
        let mut got = None;
        for _ in 0..100 {
            if let Some(d) = server.try_recv().unwrap() {
                got = Some(d);
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
        assert_eq!(got.as_deref(), Some(&b"hello"[..]));
        server.send(b"back").unwrap();
        let mut back = None;
        for _ in 0..100 {
            if let Some(d) = client.try_recv().unwrap() {
                back = Some(d);
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
        assert_eq!(back.as_deref(), Some(&b"back"[..]));
    }
}
