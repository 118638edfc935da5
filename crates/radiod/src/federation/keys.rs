//! The key expressions of a federated lab, built and parsed in one place (pure).
//!
//! | key | what |
//! |---|---|
//! | `radiod/<lab>/host/<host>` | liveliness token: the host is up |
//! | `radiod/<lab>/host/<host>/cf/<name>` | liveliness token: the host flies Crazyflie `<name>` |
//! | `radiod/<lab>/host/<host>/radio/<name>` | liveliness token: the host drives radio `<name>` |
//! | `radiod/<lab>/host/<host>/mocap/<room>` | liveliness token: the host publishes room `<room>`'s mocap |
//! | `radiod/<lab>/cf/<name>/state` | `radiod.v1.CfState` (protobuf) at `state_rate_hz`, attachment: the publishing host's name |
//! | `radiod/<lab>/mocap/<room>/frame` | `radiod.v1.MocapFrame` (protobuf): every frame of the room's mocap, from the host whose config has its source (`federation::mocap`) |
//! | `radiod/<lab>/net/agent/<n>/in` | `radiod.v1.NetPacket` (protobuf): a computation packet for agent `<n>`, after its edge's link model, for the host whose Crazyflie that agent is (it subscribes) |
//! | `radiod/<lab>/estop/<host>` | queryable: a `radiod.v1.EmergencyStopRequest` (protobuf) stops the host's part of its target; the reply is a `radiod.v1.EmergencyStopResponse`; parameter `from`: the asking host |
//! | `radiod/<lab>/cmd/<host>/<Service>/<Method>` | queryable: a forwarded command (e.g. `Flight/Takeoff`); the payload is the method's gRPC request (protobuf), the reply its response or, as an error reply, a `radiod.v1.ForwardError`; parameter `from`: the asking host |
//!
//! Lab, host, Crazyflie, radio and room names are the config's identifiers (letters, digits, `_`,
//! `-`), so none of them holds a character Zenoh gives meaning to (`/ * $ # ?`).

/// A liveliness token, parsed.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub enum Token {
    Host {
        host: String,
    },
    Cf {
        host: String,
        cf: String,
    },
    Radio {
        host: String,
        radio: String,
    },
    /// The host publishes the room's mocap frames (one publisher per room: two are an alarm).
    Mocap {
        host: String,
        room: String,
    },
}

/// Why a key is not one of ours.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum KeyError {
    #[error("{key:?} is not under radiod/{lab}/")]
    OtherLab { key: String, lab: String },
    #[error("{key:?} is not a radiod federation key")]
    Unknown { key: String },
}

/// Every key of the lab `lab`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Keys {
    lab: String,
}

impl Keys {
    pub fn new(lab: &str) -> Keys {
        Keys {
            lab: lab.to_owned(),
        }
    }

    pub fn lab(&self) -> &str {
        &self.lab
    }

    pub fn host(&self, host: &str) -> String {
        format!("radiod/{}/host/{host}", self.lab)
    }

    pub fn cf_token(&self, host: &str, cf: &str) -> String {
        format!("radiod/{}/host/{host}/cf/{cf}", self.lab)
    }

    pub fn radio_token(&self, host: &str, radio: &str) -> String {
        format!("radiod/{}/host/{host}/radio/{radio}", self.lab)
    }

    pub fn mocap_token(&self, host: &str, room: &str) -> String {
        format!("radiod/{}/host/{host}/mocap/{room}", self.lab)
    }

    pub fn state(&self, cf: &str) -> String {
        format!("radiod/{}/cf/{cf}/state", self.lab)
    }

    /// What the liveliness subscriber listens to: every host's tokens.
    pub fn all_tokens(&self) -> String {
        format!("radiod/{}/host/**", self.lab)
    }

    /// What the state subscriber listens to: every Crazyflie's state.
    pub fn all_states(&self) -> String {
        format!("radiod/{}/cf/*/state", self.lab)
    }

    /// Room `room`'s mocap frames.
    pub fn mocap_frame(&self, room: &str) -> String {
        format!("radiod/{}/mocap/{room}/frame", self.lab)
    }

    /// The room a mocap frame key is about.
    pub fn parse_mocap_frame<'k>(&self, key: &'k str) -> Result<&'k str, KeyError> {
        match self.rest(key)?.as_slice() {
            ["mocap", room, "frame"] if !room.is_empty() => Ok(*room),
            _ => Err(KeyError::Unknown {
                key: key.to_owned(),
            }),
        }
    }

    /// Host `host`'s emergency-stop queryable.
    pub fn estop(&self, host: &str) -> String {
        format!("radiod/{}/estop/{host}", self.lab)
    }

    /// What an emergency stop asks: every host's queryable.
    pub fn all_estops(&self) -> String {
        format!("radiod/{}/estop/*", self.lab)
    }

    /// The host whose emergency-stop queryable `key` is.
    pub fn parse_estop<'k>(&self, key: &'k str) -> Result<&'k str, KeyError> {
        match self.rest(key)?.as_slice() {
            ["estop", host] if !host.is_empty() => Ok(*host),
            _ => Err(KeyError::Unknown {
                key: key.to_owned(),
            }),
        }
    }

    /// Host `host`'s command queryable for `method` (`Service/Method`, e.g. `Lease/RenewLease`).
    pub fn cmd(&self, host: &str, method: &str) -> String {
        format!("radiod/{}/cmd/{host}/{method}", self.lab)
    }

    /// What host `host` declares its command queryable on: every method.
    pub fn cmds_of(&self, host: &str) -> String {
        format!("radiod/{}/cmd/{host}/*/*", self.lab)
    }

    /// The host and the `Service/Method` of a command key.
    pub fn parse_cmd<'k>(&self, key: &'k str) -> Result<(&'k str, &'k str), KeyError> {
        let prefix = format!("radiod/{}/cmd/", self.lab);
        let unknown = || KeyError::Unknown {
            key: key.to_owned(),
        };
        let Some(rest) = key.strip_prefix(prefix.as_str()) else {
            self.rest(key)?;
            return Err(unknown());
        };
        let (host, method) = rest.split_once('/').ok_or_else(unknown)?;
        match method.split('/').collect::<Vec<_>>().as_slice() {
            [service, name] if !host.is_empty() && !service.is_empty() && !name.is_empty() => {
                Ok((host, method))
            }
            _ => Err(unknown()),
        }
    }

    /// Where computation packets for agent `agent` go (its host subscribes).
    pub fn net_in(&self, agent: u8) -> String {
        format!("radiod/{}/net/agent/{agent}/in", self.lab)
    }

    /// The agent a computation packet's key is for: a decimal `0..=255`, without sign or
    /// leading zeros, so one agent has one key.
    pub fn parse_net_in(&self, key: &str) -> Result<u8, KeyError> {
        let unknown = || KeyError::Unknown {
            key: key.to_owned(),
        };
        match self.rest(key)?.as_slice() {
            ["net", "agent", n, "in"] => {
                let canonical = !n.is_empty()
                    && n.bytes().all(|b| b.is_ascii_digit())
                    && (*n == "0" || !n.starts_with('0'));
                n.parse::<u8>()
                    .ok()
                    .filter(|_| canonical)
                    .ok_or_else(unknown)
            }
            _ => Err(unknown()),
        }
    }

    /// The chunks after `radiod/<lab>/`.
    fn rest<'k>(&self, key: &'k str) -> Result<Vec<&'k str>, KeyError> {
        let prefix_ok = key
            .strip_prefix("radiod/")
            .and_then(|r| r.strip_prefix(self.lab.as_str()))
            .and_then(|r| r.strip_prefix('/'));
        match prefix_ok {
            Some(rest) => Ok(rest.split('/').collect()),
            None => Err(KeyError::OtherLab {
                key: key.to_owned(),
                lab: self.lab.clone(),
            }),
        }
    }

    pub fn parse_token(&self, key: &str) -> Result<Token, KeyError> {
        let unknown = || KeyError::Unknown {
            key: key.to_owned(),
        };
        let chunks = self.rest(key)?;
        let ok = |s: &&str| !s.is_empty();
        match chunks.as_slice() {
            ["host", host] if ok(host) => Ok(Token::Host {
                host: (*host).to_owned(),
            }),
            ["host", host, "cf", cf] if ok(host) && ok(cf) => Ok(Token::Cf {
                host: (*host).to_owned(),
                cf: (*cf).to_owned(),
            }),
            ["host", host, "radio", radio] if ok(host) && ok(radio) => Ok(Token::Radio {
                host: (*host).to_owned(),
                radio: (*radio).to_owned(),
            }),
            ["host", host, "mocap", room] if ok(host) && ok(room) => Ok(Token::Mocap {
                host: (*host).to_owned(),
                room: (*room).to_owned(),
            }),
            _ => Err(unknown()),
        }
    }

    /// The Crazyflie a state key is about.
    pub fn parse_state<'k>(&self, key: &'k str) -> Result<&'k str, KeyError> {
        match self.rest(key)?.as_slice() {
            ["cf", cf, "state"] if !cf.is_empty() => Ok(*cf),
            _ => Err(KeyError::Unknown {
                key: key.to_owned(),
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_round_trip_and_foreign_keys_are_refused() {
        let k = Keys::new("room1");
        assert_eq!(k.host("a"), "radiod/room1/host/a");
        assert_eq!(
            k.parse_token(&k.host("a")),
            Ok(Token::Host { host: "a".into() })
        );
        assert_eq!(
            k.parse_token(&k.cf_token("a", "cf3")),
            Ok(Token::Cf {
                host: "a".into(),
                cf: "cf3".into()
            })
        );
        assert_eq!(
            k.parse_token(&k.radio_token("a", "sim0")),
            Ok(Token::Radio {
                host: "a".into(),
                radio: "sim0".into()
            })
        );
        assert_eq!(k.parse_state(&k.state("cf3")), Ok("cf3"));
        assert!(matches!(
            k.parse_token("radiod/room2/host/a"),
            Err(KeyError::OtherLab { .. })
        ));
        // A lab whose name is a prefix of ours is another lab.
        assert!(matches!(
            k.parse_token("radiod/room10/host/a"),
            Err(KeyError::OtherLab { .. })
        ));
        for bad in [
            "radiod/room1/host",
            "radiod/room1/host/",
            "radiod/room1/host/a/cf",
            "radiod/room1/host/a/cf/x/y",
            "radiod/room1/host/a/gpu/x",
            "radiod/room1/cf/x",
        ] {
            assert!(
                matches!(k.parse_token(bad), Err(KeyError::Unknown { .. })),
                "{bad}"
            );
        }
        assert_eq!(k.parse_estop(&k.estop("b")), Ok("b"));
        assert!(k.parse_estop("radiod/room1/estop/").is_err());
        assert!(k.parse_estop("radiod/room1/estop/b/c").is_err());
        assert!(k.parse_estop("radiod/room2/estop/b").is_err());
        assert_eq!(
            k.parse_cmd(&k.cmd("c", "Flight/Takeoff")),
            Ok(("c", "Flight/Takeoff"))
        );
        assert_eq!(k.cmds_of("c"), "radiod/room1/cmd/c/*/*");
        for bad in [
            "radiod/room1/cmd/c",
            "radiod/room1/cmd/c/Flight",
            "radiod/room1/cmd//Flight/Takeoff",
            "radiod/room1/cmd/c/Flight/",
            "radiod/room1/cmd/c/Flight/Takeoff/x",
        ] {
            assert!(
                matches!(k.parse_cmd(bad), Err(KeyError::Unknown { .. })),
                "{bad}"
            );
        }
        assert!(matches!(
            k.parse_cmd("radiod/room2/cmd/c/Flight/Takeoff"),
            Err(KeyError::OtherLab { .. })
        ));
        assert!(k.parse_state("radiod/room1/cf//state").is_err());
        assert!(k.parse_state("radiod/room1/cf/x/pose").is_err());
    }

    #[test]
    fn mocap_frame_keys_round_trip() {
        let k = Keys::new("lab1");
        assert_eq!(k.mocap_frame("north"), "radiod/lab1/mocap/north/frame");
        assert_eq!(k.parse_mocap_frame(&k.mocap_frame("north")), Ok("north"));
        for bad in [
            "radiod/lab1/mocap//frame",
            "radiod/lab1/mocap/north",
            "radiod/lab1/mocap/north/frame/x",
            "radiod/lab1/mocap/north/pose",
        ] {
            assert!(
                matches!(k.parse_mocap_frame(bad), Err(KeyError::Unknown { .. })),
                "{bad}"
            );
        }
        assert!(matches!(
            k.parse_mocap_frame("radiod/lab2/mocap/north/frame"),
            Err(KeyError::OtherLab { .. })
        ));
    }

    #[test]
    fn computation_keys_round_trip_and_odd_agents_are_refused() {
        let k = Keys::new("room1");
        assert_eq!(k.net_in(3), "radiod/room1/net/agent/3/in");
        for a in [0u8, 7, 15, 255] {
            assert_eq!(k.parse_net_in(&k.net_in(a)), Ok(a));
        }
        for bad in [
            "radiod/room1/net/agent/256/in",
            "radiod/room1/net/agent/-1/in",
            "radiod/room1/net/agent/+1/in",
            "radiod/room1/net/agent/03/in",
            "radiod/room1/net/agent//in",
            "radiod/room1/net/agent/x/in",
            "radiod/room1/net/agent/3",
            "radiod/room1/net/agent/3/out",
            "radiod/room1/net/host/a/in",
        ] {
            assert!(
                matches!(k.parse_net_in(bad), Err(KeyError::Unknown { .. })),
                "{bad}"
            );
        }
        assert!(matches!(
            k.parse_net_in("radiod/room2/net/agent/3/in"),
            Err(KeyError::OtherLab { .. })
        ));
    }
}
