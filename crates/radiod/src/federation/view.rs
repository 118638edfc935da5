//! The federated fleet as this host sees it (pure: every input carries `now`).
//!
//! Fed by the liveliness tokens of the other hosts ([`FleetView::handle_token`]), their
//! published states ([`FleetView::handle_state`]) and this host's own Crazyflies
//! ([`FleetView::set_local`]); asked by the gRPC services.
//!
//! # Rules
//! - A remote Crazyflie is *reachable* while both its host's token and its own token live.
//! - A host whose token drops has *vanished*: its Crazyflies stay in the view, unreachable,
//!   with their last state, until the host comes back (its new tokens replace them). They are
//!   in their firmware's hands then, not in any ground station's.
//! - A Crazyflie token that drops while its host lives was removed by that host: it leaves
//!   the view after [`CF_GONE_GRACE`] (a vanishing host drops its Crazyflies' tokens and its
//!   own in one close, in no promised order; the grace keeps them as unreachable instead).
//! - A name claimed by two or more live hosts (this one counted when it flies the name) is a
//!   *conflict*: [`FleetView::claims`] lists the hosts, and neither flies it until one lets go.
//! - A room whose mocap two or more live hosts publish (this one counted when it publishes
//!   it) is a *room conflict*: [`FleetView::room_conflict`] lists the hosts. Each publisher's
//!   frames carry their own epoch, so a subscriber would follow whichever started last; the
//!   alarm says so on every host that sees it, until all but one stop.
//! - A state is kept only from a host whose token claims that Crazyflie.
//! - Bounded: at most [`MAX_HOSTS`] remote hosts and [`MAX_REMOTE_CFS`] remote Crazyflies;
//!   tokens beyond are refused and counted ([`ViewStats::refused`]).

use std::collections::{BTreeMap, BTreeSet};
use std::time::Duration;

use radiod_api::v1 as pb;

use super::keys::Token;

/// How long a Crazyflie token that dropped while its host lives stays in the view (as
/// unreachable) before it counts as removed by its host.
pub const CF_GONE_GRACE: Duration = Duration::from_millis(500);
/// Remote hosts a view holds at most.
pub const MAX_HOSTS: usize = 64;
/// Remote Crazyflies a view holds at most (every host's, together).
pub const MAX_REMOTE_CFS: usize = 4096;

/// What changed, for the log.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ViewEvent {
    HostUp {
        host: String,
    },
    /// The host's token dropped; these were its Crazyflies, now unreachable.
    HostVanished {
        host: String,
        cfs: Vec<String>,
    },
    /// The host took a Crazyflie out of the fleet.
    CfGone {
        host: String,
        cf: String,
    },
    /// A name claimed by two or more hosts (sorted).
    Conflict {
        cf: String,
        hosts: Vec<String>,
    },
    ConflictCleared {
        cf: String,
    },
    /// A room whose mocap two or more hosts publish (sorted).
    RoomConflict {
        room: String,
        hosts: Vec<String>,
    },
    RoomConflictCleared {
        room: String,
    },
}

/// Counters since the view was made.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ViewStats {
    pub tokens: u64,
    pub states: u64,
    /// States from a host with no token for that Crazyflie, or of this host's own ones.
    pub states_ignored: u64,
    /// Tokens refused because the view was full.
    pub refused: u64,
}

#[derive(Debug, Clone, Default)]
struct RemoteEntry {
    token: bool,
    token_lost_at: Option<Duration>,
    state: Option<pb::CfState>,
    state_at: Option<Duration>,
}

#[derive(Debug, Clone, Default)]
struct Host {
    alive: bool,
    vanished_at: Option<Duration>,
    cfs: BTreeMap<String, RemoteEntry>,
    radios: BTreeSet<String>,
    /// The rooms whose mocap it publishes.
    rooms: BTreeSet<String>,
}

/// One remote Crazyflie as the API shows it.
#[derive(Debug, Clone, PartialEq)]
pub struct RemoteCf {
    pub name: String,
    /// The host that flies it (the first by name when several claim it).
    pub host: String,
    pub reachable: bool,
    /// Every live host that claims it, when more than one does (sorted); else empty.
    pub claimed_by: Vec<String>,
    /// Its last published state, and how old it is.
    pub state: Option<pb::CfState>,
    pub state_age: Option<Duration>,
    /// Since when its host has been gone, if it has.
    pub vanished_for: Option<Duration>,
}

/// A host in the view.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct HostInfo {
    pub name: String,
    pub alive: bool,
    pub cfs: usize,
    pub radios: Vec<String>,
}

/// The federated fleet seen from host `me`.
#[derive(Debug, Clone)]
pub struct FleetView {
    me: String,
    local: BTreeSet<String>,
    hosts: BTreeMap<String, Host>,
    conflicts: BTreeMap<String, Vec<String>>,
    /// The rooms whose mocap this host publishes.
    local_rooms: BTreeSet<String>,
    room_conflicts: BTreeMap<String, Vec<String>>,
    stats: ViewStats,
}

impl FleetView {
    pub fn new(me: &str) -> FleetView {
        FleetView {
            me: me.to_owned(),
            local: BTreeSet::new(),
            hosts: BTreeMap::new(),
            conflicts: BTreeMap::new(),
            local_rooms: BTreeSet::new(),
            room_conflicts: BTreeMap::new(),
            stats: ViewStats::default(),
        }
    }

    pub fn me(&self) -> &str {
        &self.me
    }

    pub fn stats(&self) -> ViewStats {
        self.stats
    }

    /// This host's own Crazyflies (the fleet's names now).
    pub fn set_local(&mut self, names: impl IntoIterator<Item = String>) -> Vec<ViewEvent> {
        self.local = names.into_iter().collect();
        self.recheck()
    }

    /// The rooms whose mocap this host publishes.
    pub fn set_local_rooms(&mut self, rooms: impl IntoIterator<Item = String>) -> Vec<ViewEvent> {
        self.local_rooms = rooms.into_iter().collect();
        self.recheck()
    }

    fn remote_cfs(&self) -> usize {
        self.hosts.values().map(|h| h.cfs.len()).sum()
    }

    /// A token appeared (`alive`) or dropped.
    pub fn handle_token(&mut self, now: Duration, token: &Token, alive: bool) -> Vec<ViewEvent> {
        self.stats.tokens += 1;
        let host_name = match token {
            Token::Host { host }
            | Token::Cf { host, .. }
            | Token::Radio { host, .. }
            | Token::Mocap { host, .. } => host,
        };
        // Our own tokens come back to us through our own subscriber.
        if *host_name == self.me {
            return Vec::new();
        }
        if !self.hosts.contains_key(host_name) {
            if !alive {
                return Vec::new();
            }
            if self.hosts.len() >= MAX_HOSTS {
                self.stats.refused += 1;
                return Vec::new();
            }
        }
        let full = self.remote_cfs() >= MAX_REMOTE_CFS;
        let mut events = Vec::new();
        let host = self.hosts.entry(host_name.clone()).or_default();
        // Any token of a host means its session is up.
        if alive && !host.alive {
            host.alive = true;
            host.vanished_at = None;
            // What a previous life left behind: the host declares what it has anew.
            host.cfs.retain(|_, c| c.token);
            events.push(ViewEvent::HostUp {
                host: host_name.clone(),
            });
        }
        match token {
            Token::Host { .. } => {
                if !alive && host.alive {
                    host.alive = false;
                    host.vanished_at = Some(now);
                    host.rooms.clear();
                    for c in host.cfs.values_mut() {
                        if c.token {
                            c.token = false;
                            c.token_lost_at = Some(now);
                        }
                    }
                    events.push(ViewEvent::HostVanished {
                        host: host_name.clone(),
                        cfs: host.cfs.keys().cloned().collect(),
                    });
                }
            }
            Token::Cf { cf, .. } => {
                if alive {
                    if !host.cfs.contains_key(cf) && full {
                        self.stats.refused += 1;
                    } else {
                        let e = host.cfs.entry(cf.clone()).or_default();
                        e.token = true;
                        e.token_lost_at = None;
                    }
                } else if let Some(e) = host.cfs.get_mut(cf) {
                    e.token = false;
                    e.token_lost_at = Some(now);
                }
            }
            Token::Radio { radio, .. } => {
                if alive {
                    host.radios.insert(radio.clone());
                } else {
                    host.radios.remove(radio);
                }
            }
            Token::Mocap { room, .. } => {
                // At most one per room a host's config has; bounded by MAX_HOSTS hosts' rooms.
                if alive {
                    host.rooms.insert(room.clone());
                } else {
                    host.rooms.remove(room);
                }
            }
        }
        events.extend(self.recheck());
        events
    }

    /// A state published under `radiod/<lab>/cf/<cf>/state` by `host` (the sample's
    /// attachment).
    pub fn handle_state(&mut self, now: Duration, cf: &str, host: &str, state: pb::CfState) {
        let entry = self
            .hosts
            .get_mut(host)
            .filter(|h| h.alive)
            .and_then(|h| h.cfs.get_mut(cf))
            .filter(|e| e.token);
        match entry {
            Some(e) if host != self.me => {
                self.stats.states += 1;
                e.state = Some(state);
                e.state_at = Some(now);
            }
            _ => self.stats.states_ignored += 1,
        }
    }

    /// Time passes: Crazyflies their live host removed leave after [`CF_GONE_GRACE`].
    pub fn poll(&mut self, now: Duration) -> Vec<ViewEvent> {
        let mut events = Vec::new();
        for (name, h) in &mut self.hosts {
            if !h.alive {
                continue;
            }
            h.cfs.retain(|cf, e| {
                let gone = !e.token
                    && e.token_lost_at
                        .is_some_and(|t| now.saturating_sub(t) >= CF_GONE_GRACE);
                if gone {
                    events.push(ViewEvent::CfGone {
                        host: name.clone(),
                        cf: cf.clone(),
                    });
                }
                !gone
            });
        }
        if !events.is_empty() {
            events.extend(self.recheck());
        }
        events
    }

    /// The live hosts claiming `cf`, this one included, sorted.
    fn claimants(&self, cf: &str) -> Vec<String> {
        let mut out: Vec<String> = self
            .hosts
            .iter()
            .filter(|(_, h)| h.alive && h.cfs.get(cf).is_some_and(|e| e.token))
            .map(|(n, _)| n.clone())
            .collect();
        if self.local.contains(cf) {
            out.push(self.me.clone());
            out.sort();
        }
        out
    }

    /// Conflicts now against those known: events for what started or ended.
    fn recheck(&mut self) -> Vec<ViewEvent> {
        let mut names: BTreeSet<&String> = self.local.iter().collect();
        for h in self.hosts.values() {
            names.extend(h.cfs.keys());
        }
        let now: BTreeMap<String, Vec<String>> = names
            .into_iter()
            .map(|n| (n.clone(), self.claimants(n)))
            .filter(|(_, hosts)| hosts.len() > 1)
            .collect();
        let mut events = Vec::new();
        for (cf, hosts) in &now {
            if self.conflicts.get(cf) != Some(hosts) {
                events.push(ViewEvent::Conflict {
                    cf: cf.clone(),
                    hosts: hosts.clone(),
                });
            }
        }
        for cf in self.conflicts.keys() {
            if !now.contains_key(cf) {
                events.push(ViewEvent::ConflictCleared { cf: cf.clone() });
            }
        }
        self.conflicts = now;
        events.extend(self.recheck_rooms());
        events
    }

    /// Room conflicts now against those known: events for what started or ended.
    fn recheck_rooms(&mut self) -> Vec<ViewEvent> {
        let mut publishers: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
        for r in &self.local_rooms {
            publishers
                .entry(r.clone())
                .or_default()
                .insert(self.me.clone());
        }
        for (n, h) in self.hosts.iter().filter(|(_, h)| h.alive) {
            for r in &h.rooms {
                publishers.entry(r.clone()).or_default().insert(n.clone());
            }
        }
        let now: BTreeMap<String, Vec<String>> = publishers
            .into_iter()
            .filter(|(_, hosts)| hosts.len() > 1)
            .map(|(r, hosts)| (r, hosts.into_iter().collect()))
            .collect();
        let mut events = Vec::new();
        for (room, hosts) in &now {
            if self.room_conflicts.get(room) != Some(hosts) {
                events.push(ViewEvent::RoomConflict {
                    room: room.clone(),
                    hosts: hosts.clone(),
                });
            }
        }
        for room in self.room_conflicts.keys() {
            if !now.contains_key(room) {
                events.push(ViewEvent::RoomConflictCleared { room: room.clone() });
            }
        }
        self.room_conflicts = now;
        events
    }

    /// The hosts publishing `room`'s mocap when two or more do (this one included), else
    /// `None`.
    pub fn room_conflict(&self, room: &str) -> Option<&[String]> {
        self.room_conflicts.get(room).map(Vec::as_slice)
    }

    /// The hosts claiming `cf` when two or more do (this one included), else `None`.
    pub fn conflict(&self, cf: &str) -> Option<&[String]> {
        self.conflicts.get(cf).map(Vec::as_slice)
    }

    /// `name` as a remote Crazyflie, if another host has it and this one does not.
    pub fn remote(&self, now: Duration, name: &str) -> Option<RemoteCf> {
        if self.local.contains(name) {
            return None;
        }
        // The live claimant first, then the first by name.
        let (host, h, e) = self
            .hosts
            .iter()
            .filter_map(|(n, h)| h.cfs.get(name).map(|e| (n, h, e)))
            .max_by_key(|(n, h, e)| (h.alive && e.token, std::cmp::Reverse(*n)))?;
        Some(RemoteCf {
            name: name.to_owned(),
            host: host.clone(),
            reachable: h.alive && e.token,
            claimed_by: self.conflicts.get(name).cloned().unwrap_or_default(),
            state: e.state.clone(),
            state_age: e.state_at.map(|t| now.saturating_sub(t)),
            vanished_for: h.vanished_at.map(|t| now.saturating_sub(t)),
        })
    }

    /// Every remote Crazyflie, by name.
    pub fn remotes(&self, now: Duration) -> Vec<RemoteCf> {
        let names: BTreeSet<&String> = self.hosts.values().flat_map(|h| h.cfs.keys()).collect();
        names
            .into_iter()
            .filter_map(|n| self.remote(now, n))
            .collect()
    }

    /// The host that flies `name`, if it is remote.
    pub fn owner(&self, name: &str) -> Option<String> {
        self.remote(Duration::ZERO, name).map(|r| r.host)
    }

    /// The remote hosts, by name.
    pub fn hosts(&self) -> Vec<HostInfo> {
        self.hosts
            .iter()
            .map(|(n, h)| HostInfo {
                name: n.clone(),
                alive: h.alive,
                cfs: h.cfs.len(),
                radios: h.radios.iter().cloned().collect(),
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn host(h: &str) -> Token {
        Token::Host { host: h.into() }
    }
    fn cf(h: &str, c: &str) -> Token {
        Token::Cf {
            host: h.into(),
            cf: c.into(),
        }
    }
    fn ms(n: u64) -> Duration {
        Duration::from_millis(n)
    }
    fn state(name: &str) -> pb::CfState {
        pb::CfState {
            cf: name.into(),
            state: pb::FlightState::Ready as i32,
            ..pb::CfState::default()
        }
    }

    #[test]
    fn a_vanished_hosts_crazyflies_stay_unreachable_until_it_returns() {
        let mut v = FleetView::new("a");
        v.set_local(["cf1".to_owned()]);
        assert_eq!(
            v.handle_token(ms(0), &cf("c", "cf5"), true),
            [ViewEvent::HostUp { host: "c".into() }]
        );
        v.handle_token(ms(0), &host("c"), true);
        v.handle_state(ms(10), "cf5", "c", state("cf5"));
        let r = v.remote(ms(30), "cf5").unwrap();
        assert!(r.reachable);
        assert_eq!((r.host.as_str(), r.state_age), ("c", Some(ms(20))));
        assert_eq!(v.owner("cf5").as_deref(), Some("c"));
        // Local names are never remote.
        assert!(v.remote(ms(30), "cf1").is_none());

        // The close drops the Crazyflie's token first, then the host's.
        assert!(v.handle_token(ms(100), &cf("c", "cf5"), false).is_empty());
        assert!(!v.remote(ms(100), "cf5").unwrap().reachable);
        assert_eq!(
            v.handle_token(ms(101), &host("c"), false),
            [ViewEvent::HostVanished {
                host: "c".into(),
                cfs: vec!["cf5".into()]
            }]
        );
        // Long past the grace it is still there, unreachable, with its last state.
        assert!(v.poll(ms(10_000)).is_empty());
        let r = v.remote(ms(10_000), "cf5").unwrap();
        assert!(!r.reachable);
        assert_eq!(r.vanished_for, Some(ms(9_899)));
        assert!(r.state.is_some());
        // A state from a vanished host is not taken.
        v.handle_state(ms(10_001), "cf5", "c", state("cf5"));
        assert_eq!(v.stats().states_ignored, 1);

        // Back, without cf5 this time: cf5 is forgotten.
        v.handle_token(ms(20_000), &host("c"), true);
        v.handle_token(ms(20_000), &cf("c", "cf6"), true);
        assert!(v.remote(ms(20_000), "cf5").is_none());
        assert!(v.remote(ms(20_000), "cf6").unwrap().reachable);
    }

    #[test]
    fn a_crazyflie_its_live_host_removed_leaves_after_the_grace() {
        let mut v = FleetView::new("a");
        v.handle_token(ms(0), &host("b"), true);
        v.handle_token(ms(0), &cf("b", "cf2"), true);
        v.handle_token(ms(100), &cf("b", "cf2"), false);
        assert!(v.poll(ms(100) + CF_GONE_GRACE - ms(1)).is_empty());
        assert!(v.remote(ms(550), "cf2").is_some());
        assert_eq!(
            v.poll(ms(100) + CF_GONE_GRACE),
            [ViewEvent::CfGone {
                host: "b".into(),
                cf: "cf2".into()
            }]
        );
        assert!(v.remotes(ms(700)).is_empty());
        assert_eq!(v.hosts()[0].cfs, 0);
    }

    #[test]
    fn a_name_claimed_by_two_hosts_is_a_conflict_on_both_until_one_lets_go() {
        let mut a = FleetView::new("a");
        a.set_local(["cf1".to_owned()]);
        let ev = a.handle_token(ms(0), &cf("b", "cf1"), true);
        assert!(
            ev.contains(&ViewEvent::Conflict {
                cf: "cf1".into(),
                hosts: vec!["a".into(), "b".into()]
            }),
            "{ev:?}"
        );
        assert_eq!(
            a.conflict("cf1"),
            Some(&["a".to_owned(), "b".to_owned()][..])
        );
        // b's own view says the same.
        let mut b = FleetView::new("b");
        b.set_local(["cf1".to_owned()]);
        b.handle_token(ms(0), &cf("a", "cf1"), true);
        assert_eq!(b.conflict("cf1"), a.conflict("cf1"));
        // b lets go.
        assert_eq!(
            a.handle_token(ms(5), &cf("b", "cf1"), false),
            [ViewEvent::ConflictCleared { cf: "cf1".into() }]
        );
        assert_eq!(a.conflict("cf1"), None);

        // Two remote hosts claiming one name: listed once, both named.
        a.handle_token(ms(10), &cf("c", "cf9"), true);
        a.handle_token(ms(10), &cf("d", "cf9"), true);
        let r = a.remote(ms(10), "cf9").unwrap();
        assert_eq!(r.claimed_by, ["c", "d"]);
        assert_eq!(r.host, "c");
        assert_eq!(a.remotes(ms(10)).len(), 1);
        // Our own name going away clears our part.
        a.set_local(Vec::new());
        assert_eq!(a.conflict("cf1"), None);
    }

    fn room(h: &str, r: &str) -> Token {
        Token::Mocap {
            host: h.into(),
            room: r.into(),
        }
    }

    #[test]
    fn a_room_two_hosts_publish_is_an_alarm_on_both_until_one_stops() {
        // Host a publishes "north"; b publishes "south", then "north" too.
        let mut a = FleetView::new("a");
        let mut b = FleetView::new("b");
        assert!(a.set_local_rooms(["north".to_owned()]).is_empty());
        assert!(b.set_local_rooms(["south".to_owned()]).is_empty());
        a.handle_token(ms(0), &host("b"), true);
        a.handle_token(ms(0), &room("b", "south"), true);
        b.handle_token(ms(0), &host("a"), true);
        b.handle_token(ms(0), &room("a", "north"), true);
        assert_eq!(a.room_conflict("north"), None);
        assert_eq!(b.room_conflict("south"), None);
        let both = vec!["a".to_owned(), "b".to_owned()];
        let alarm = ViewEvent::RoomConflict {
            room: "north".into(),
            hosts: both.clone(),
        };
        assert_eq!(
            a.handle_token(ms(10), &room("b", "north"), true),
            vec![alarm.clone()]
        );
        assert_eq!(
            b.set_local_rooms(["south".into(), "north".into()]),
            vec![alarm]
        );
        assert_eq!(a.room_conflict("north"), Some(both.as_slice()));
        assert_eq!(b.room_conflict("north"), Some(both.as_slice()));
        assert_eq!(a.room_conflict("south"), None);
        // A third host that publishes neither sees it too.
        let mut c = FleetView::new("c");
        c.handle_token(ms(0), &room("a", "north"), true);
        c.handle_token(ms(0), &room("b", "north"), true);
        assert_eq!(c.room_conflict("north"), Some(both.as_slice()));
        // b stops publishing north: cleared on both.
        let cleared = vec![ViewEvent::RoomConflictCleared {
            room: "north".into(),
        }];
        assert_eq!(a.handle_token(ms(20), &room("b", "north"), false), cleared);
        assert_eq!(b.set_local_rooms(["south".to_owned()]), cleared);
        assert_eq!(a.room_conflict("north"), None);
        // A publisher that vanishes ends the alarm with it.
        c.handle_token(ms(30), &host("b"), false);
        assert_eq!(c.room_conflict("north"), None);
    }

    #[test]
    fn own_tokens_foreign_states_and_a_full_view_are_counted_not_kept() {
        let mut v = FleetView::new("a");
        assert!(v.handle_token(ms(0), &cf("a", "cf1"), true).is_empty());
        assert!(v.hosts().is_empty());
        v.handle_token(ms(0), &cf("b", "cf2"), true);
        // b publishing a state for a name it holds no token for.
        v.handle_state(ms(1), "cf3", "b", state("cf3"));
        v.handle_state(ms(1), "cf2", "z", state("cf2"));
        assert_eq!(v.stats().states_ignored, 2);
        assert!(v.remote(ms(1), "cf2").unwrap().state.is_none());
        // A dropped token of a host never seen adds nothing.
        v.handle_token(ms(1), &host("q"), false);
        assert_eq!(v.hosts().len(), 1);
        for i in 0..MAX_HOSTS + 3 {
            v.handle_token(ms(2), &host(&format!("h{i}")), true);
        }
        assert_eq!(v.hosts().len(), MAX_HOSTS);
        assert_eq!(v.stats().refused, 4);
        v.handle_token(
            ms(3),
            &Token::Radio {
                host: "b".into(),
                radio: "r0".into(),
            },
            true,
        );
        assert_eq!(v.hosts()[0].radios, ["r0"]);
    }
}
