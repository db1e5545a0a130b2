//! A scripted master on the virtual bus, in simulated time.
#![allow(dead_code)]

use vscreen_can::cansimple::{self, CmdId, Message, NodeId, ProtocolVersion};
use vscreen_can::{CanBus, Clock, Frame, Rx, SimClock, VbusConfig, VbusEndpoint, VirtualBus};
use vscreen_plant::{FaultPlan, Plant, PlantConfig};

/// One millisecond, ns.
pub const MS: u64 = 1_000_000;

/// What the master saw, with the time it read it.
#[derive(Clone, Debug)]
pub struct Seen {
    pub t_ns: u64,
    pub frame: Frame,
    /// Decoded for node 0 / protocol 0.6, if it decodes.
    pub msg: Option<Message>,
}

pub struct Harness {
    pub clock: SimClock,
    pub vbus: VirtualBus,
    pub plant: Plant<VbusEndpoint>,
    pub master: VbusEndpoint,
    pub node: NodeId,
    pub version: ProtocolVersion,
    pub seen: Vec<Seen>,
    pub events: Vec<(u64, vscreen_can::BusEvent)>,
}

impl Harness {
    pub fn new(cfg: PlantConfig) -> Harness {
        Harness::with_faults(cfg, FaultPlan::none())
    }

    pub fn with_faults(cfg: PlantConfig, faults: FaultPlan) -> Harness {
        let clock = SimClock::new();
        let vbus = VirtualBus::new(
            VbusConfig {
                rx_queue_len: 1 << 16,
                ..VbusConfig::default()
            },
            clock.clone(),
        );
        let plant_ep = vbus.endpoint("plant");
        let master = vbus.endpoint("master");
        let node = NodeId::new(cfg.can.node_id).unwrap();
        let version = cfg.can.protocol;
        let mut plant = Plant::with_faults(cfg, plant_ep, faults).unwrap();
        plant.attach_vbus(vbus.clone());
        let mut h = Harness {
            clock,
            vbus,
            plant,
            master,
            node,
            version,
            seen: Vec::new(),
            events: Vec::new(),
        };
        // Plant time 0: first tick.
        h.plant.advance_to(0);
        h.drain();
        h
    }

    pub fn now_ns(&self) -> u64 {
        self.clock.now_ns()
    }

    pub fn send(&mut self, msg: Message) {
        let f = cansimple::encode(self.node, &msg);
        self.master.try_send(&f).unwrap();
    }

    pub fn send_frame(&mut self, f: Frame) {
        self.master.try_send(&f).unwrap();
    }

    pub fn request(&mut self, cmd: CmdId) {
        self.send(Message::Request(cmd));
    }

    pub fn drain(&mut self) {
        let t = self.clock.now_ns();
        while let Some(item) = self.master.try_recv().unwrap() {
            match item {
                Rx::Frame(r) => {
                    let msg = cansimple::decode(&r.frame, self.version)
                        .ok()
                        .filter(|(n, _)| *n == self.node)
                        .map(|(_, m)| m);
                    self.seen.push(Seen {
                        t_ns: t,
                        frame: r.frame,
                        msg,
                    });
                }
                Rx::Event(e) => self.events.push((t, e)),
            }
        }
    }

    /// Advance 1 ms at a time for `ms` milliseconds, calling `each(self)` before every step.
    pub fn run_ms_with(&mut self, ms: u64, mut each: impl FnMut(&mut Harness)) {
        for _ in 0..ms {
            each(self);
            self.clock.advance_ns(MS);
            let now = self.clock.now_ns();
            self.plant.advance_to(now);
            self.drain();
        }
    }

    pub fn run_ms(&mut self, ms: u64) {
        self.run_ms_with(ms, |_| {});
    }

    /// Messages seen at or after `from_ns`, by command.
    pub fn count(&self, cmd: CmdId, from_ns: u64, to_ns: u64) -> usize {
        self.seen
            .iter()
            .filter(|s| s.t_ns >= from_ns && s.t_ns < to_ns)
            .filter(|s| s.msg.map(|m| m.cmd()) == Some(cmd))
            .count()
    }

    pub fn last(&self, cmd: CmdId) -> Option<Message> {
        self.seen
            .iter()
            .rev()
            .filter_map(|s| s.msg)
            .find(|m| m.cmd() == cmd)
    }

    pub fn last_heartbeat(&self) -> cansimple::Heartbeat {
        match self.last(CmdId::Heartbeat) {
            Some(Message::Heartbeat(h)) => h,
            other => panic!("no 0.6 heartbeat seen: {other:?}"),
        }
    }

    pub fn clear_seen(&mut self) {
        self.seen.clear();
    }
}
