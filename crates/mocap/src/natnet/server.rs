//! The sans-IO NatNet server (emitter) side, as Motive behaves towards a client.
//!
//! The caller owns the command socket and the data socket. It feeds each command datagram
//! with its source address to [`NatNetServer::handle_command`], sends what
//! [`NatNetServer::poll_transmit`] returns, and for each frame sends
//! [`NatNetServer::encode_frame`] to the multicast group or to every address in
//! [`NatNetServer::unicast_subscribers`].

use std::collections::{BTreeMap, VecDeque};
use std::net::SocketAddr;
use std::time::Duration;

use super::codec::{
    decode, encode, EncodeError, Frame, Limits, Message, ModelDef, NatNetError, ServerInfo, Version,
};

/// Server settings.
#[derive(Debug, Clone, PartialEq)]
pub struct ServerConfig {
    /// What NAT_SERVERINFO says; `natnet_version` is also the bitstream frames are encoded in.
    pub info: ServerInfo,
    /// A unicast client that sent nothing (connect, keep-alive, request) for this long is
    /// dropped, as Motive does.
    pub client_timeout: Duration,
    /// Unicast subscribers beyond this are refused (their NAT_CONNECT is still answered).
    pub max_clients: usize,
}

/// Replies queued beyond this are dropped oldest-first: a client flooding requests must not
/// make the emitter grow.
const MAX_REPLIES: usize = 64;

/// Sans-IO NatNet emitter.
#[derive(Debug)]
pub struct NatNetServer {
    config: ServerConfig,
    models: ModelDef,
    clients: BTreeMap<SocketAddr, Duration>,
    replies: VecDeque<(SocketAddr, Vec<u8>)>,
    last_frame: Option<Vec<u8>>,
    limits: Limits,
}

impl NatNetServer {
    pub fn new(config: ServerConfig, models: ModelDef) -> Self {
        Self {
            config,
            models,
            clients: BTreeMap::new(),
            replies: VecDeque::new(),
            last_frame: None,
            limits: Limits::default(),
        }
    }

    pub fn version(&self) -> Version {
        self.config.info.natnet_version
    }

    /// Replaces the model definitions. The next frame should set params bit 1 so clients
    /// re-request them.
    pub fn set_model_def(&mut self, models: ModelDef) {
        self.models = models;
    }

    fn reply(&mut self, to: SocketAddr, msg: &Message) -> Result<(), EncodeError> {
        let bytes = encode(msg, self.version())?;
        if self.replies.len() >= MAX_REPLIES {
            self.replies.pop_front();
        }
        self.replies.push_back((to, bytes));
        Ok(())
    }

    fn touch(&mut self, now: Duration, from: SocketAddr) {
        if self.clients.contains_key(&from) || self.clients.len() < self.config.max_clients {
            self.clients.insert(from, now);
        }
    }

    /// Handles one datagram received on the command port.
    pub fn handle_command(
        &mut self,
        now: Duration,
        from: SocketAddr,
        bytes: &[u8],
    ) -> Result<(), NatNetError> {
        let msg = decode(bytes, self.version(), &self.limits)?;
        // Encoding our own replies only fails if the configured names are invalid; that is a
        // configuration bug, surfaced once as a refused reply rather than a panic.
        let _ = match msg {
            Message::Connect(_) => {
                self.touch(now, from);
                let info = Message::ServerInfo(self.config.info.clone());
                self.reply(from, &info)
            }
            Message::RequestModelDef => {
                self.touch(now, from);
                let m = Message::ModelDef(self.models.clone());
                self.reply(from, &m)
            }
            Message::KeepAlive => {
                self.touch(now, from);
                Ok(())
            }
            Message::Disconnect => {
                self.clients.remove(&from);
                Ok(())
            }
            Message::RequestFrameOfData => {
                self.touch(now, from);
                if let Some(f) = self.last_frame.clone() {
                    self.replies.push_back((from, f));
                }
                Ok(())
            }
            Message::Request(_) => {
                self.touch(now, from);
                // Commands are acknowledged with an i32 0 ("succeeded"); the emitter has no
                // recording, timeline or bitstream switching to act on.
                self.reply(from, &Message::Response(0i32.to_le_bytes().to_vec()))
            }
            _ => self.reply(from, &Message::UnrecognizedRequest),
        };
        Ok(())
    }

    /// The next reply to send from the command port.
    pub fn poll_transmit(&mut self) -> Option<(SocketAddr, Vec<u8>)> {
        self.replies.pop_front()
    }

    /// Encodes a frame in the server's bitstream version and remembers it for
    /// NAT_REQUEST_FRAMEOFDATA.
    pub fn encode_frame(&mut self, frame: &Frame) -> Result<Vec<u8>, EncodeError> {
        let bytes = encode(&Message::FrameOfData(frame.clone()), self.version())?;
        self.last_frame = Some(bytes.clone());
        Ok(bytes)
    }

    /// Unicast clients still alive at `now`; expired ones are forgotten.
    pub fn unicast_subscribers(&mut self, now: Duration) -> Vec<SocketAddr> {
        let timeout = self.config.client_timeout;
        self.clients
            .retain(|_, seen| now.saturating_sub(*seen) < timeout);
        self.clients.keys().copied().collect()
    }
}
