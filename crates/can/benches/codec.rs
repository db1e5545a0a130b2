//! Encode and decode of the two hot CANSimple messages (target: tens of ns, no allocation;
//! the no-allocation half is proven by `tests/no_alloc.rs`).

use criterion::{criterion_group, criterion_main, Criterion};
use std::hint::black_box;
use vscreen_can::cansimple::{self, EncoderEstimates, Message, NodeId, ProtocolVersion};
use vscreen_can::telemetry;

fn codec(c: &mut Criterion) {
    let node = NodeId::new(0).unwrap();
    let torque = Message::set_input_torque(0.05);
    let est = Message::EncoderEstimates(EncoderEstimates::from_rad(1.2, 31.4));
    let torque_frame = cansimple::encode(node, &torque);
    let est_frame = cansimple::encode(node, &est);

    c.bench_function("encode Set_Input_Torque", |b| {
        b.iter(|| cansimple::encode(black_box(node), black_box(&torque)))
    });
    c.bench_function("decode Set_Input_Torque", |b| {
        b.iter(|| cansimple::decode(black_box(&torque_frame), ProtocolVersion::V0_6))
    });
    c.bench_function("encode Get_Encoder_Estimates", |b| {
        b.iter(|| cansimple::encode(black_box(node), black_box(&est)))
    });
    c.bench_function("decode Get_Encoder_Estimates", |b| {
        b.iter(|| cansimple::decode(black_box(&est_frame), ProtocolVersion::V0_6))
    });
    let crank = telemetry::CrankState {
        q_rad: 1.0,
        qd_rad_s: 30.0,
        qdd_pred_rad_s2: 100.0,
        residual_rad: 1e-3,
    };
    c.bench_function("encode VS_Crank_State", |b| {
        b.iter(|| telemetry::encode_crank(black_box(&crank)))
    });
}

criterion_group!(benches, codec);
criterion_main!(benches);
