//! Independent ROS 2 peer for the lidar_registration interop test.
//!
//! Written on `ros2-client` (pure Rust ROS 2 over RustDDS), i.e. a ROS 2 implementation that
//! shares no code with our Cyclone DDS backend. It
//!   * publishes `--count` PointCloud2 clouds of `--points` points (x, y, z, intensity float32,
//!     ring uint16, time float32 = 22 bytes a point) on `--pub` at `--rate` Hz, with content
//!     that the Python side regenerates independently (see `fill_cloud`), and prints one JSON
//!     line per cloud sent with the CRC-32 of its data;
//!   * subscribes to `--sub` and prints one JSON line per cloud received with the CRC-32 of its
//!     data, its width, header stamp and frame_id;
//!   * prints the ROS 2 node names it learns from `ros_discovery_info`.
//! Both endpoints use the ROS default QoS (reliable, keep-last 10, volatile) set explicitly:
//! ros2-client's own default subscription QoS is best-effort depth 1.
//! It exits after `--count` clouds are received (or `--timeout` seconds) and prints a summary.

use std::collections::BTreeSet;
use std::time::{Duration, Instant};

use ros2_client::{
    Context, ContextOptions, MessageTypeName, Name, NodeName, NodeOptions, QosProfile,
    qos::{Durability, History, WhenFull},
};
use ros2_client::NodeEvent;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Serialize, Deserialize)]
struct Time {
    sec: i32,
    nanosec: u32,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct Header {
    stamp: Time,
    frame_id: String,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct PointField {
    name: String,
    offset: u32,
    datatype: u8,
    count: u32,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct PointCloud2 {
    header: Header,
    height: u32,
    width: u32,
    fields: Vec<PointField>,
    is_bigendian: bool,
    point_step: u32,
    row_step: u32,
    data: Vec<u8>,
    is_dense: bool,
}

const POINT_STEP: usize = 22;

/// Cloud `seq` of `n` points: x = 0.01 i, y = seq, z = -0.001 i, intensity = i mod 256,
/// ring = i mod 16, time = 0.1 i / n (all little-endian). The Python test builds the same
/// array with numpy and compares it with what our node received.
fn fill_cloud(seq: u32, n: usize, stamp_ns: i64) -> PointCloud2 {
    let mut data = vec![0u8; n * POINT_STEP];
    for i in 0..n {
        let p = &mut data[i * POINT_STEP..(i + 1) * POINT_STEP];
        p[0..4].copy_from_slice(&(0.01f32 * i as f32).to_le_bytes());
        p[4..8].copy_from_slice(&(seq as f32).to_le_bytes());
        p[8..12].copy_from_slice(&(-0.001f32 * i as f32).to_le_bytes());
        p[12..16].copy_from_slice(&((i % 256) as f32).to_le_bytes());
        p[16..18].copy_from_slice(&((i % 16) as u16).to_le_bytes());
        p[18..22].copy_from_slice(&(0.1f32 * i as f32 / n as f32).to_le_bytes());
    }
    let field = |name: &str, offset: u32, datatype: u8| PointField {
        name: name.to_string(),
        offset,
        datatype,
        count: 1,
    };
    PointCloud2 {
        header: Header {
            stamp: Time {
                sec: (stamp_ns / 1_000_000_000) as i32,
                nanosec: (stamp_ns % 1_000_000_000) as u32,
            },
            frame_id: "lidar".to_string(),
        },
        height: 1,
        width: n as u32,
        fields: vec![
            field("x", 0, 7),
            field("y", 4, 7),
            field("z", 8, 7),
            field("intensity", 12, 7),
            field("ring", 16, 4),
            field("time", 18, 7),
        ],
        is_bigendian: false,
        point_step: POINT_STEP as u32,
        row_step: (n * POINT_STEP) as u32,
        data,
        is_dense: true,
    }
}

struct Args {
    domain: u16,
    sub: String,
    publ: String,
    count: usize,
    points: usize,
    rate: f64,
    timeout: f64,
}

fn parse_args() -> Args {
    let mut a = Args {
        domain: 0,
        sub: "/interop/out".into(),
        publ: "/interop/in".into(),
        count: 10,
        points: 130_000,
        rate: 10.0,
        timeout: 60.0,
    };
    let argv: Vec<String> = std::env::args().collect();
    let mut i = 1;
    while i + 1 < argv.len() {
        let v = argv[i + 1].clone();
        match argv[i].as_str() {
            "--domain" => a.domain = v.parse().expect("--domain"),
            "--sub" => a.sub = v,
            "--pub" => a.publ = v,
            "--count" => a.count = v.parse().expect("--count"),
            "--points" => a.points = v.parse().expect("--points"),
            "--rate" => a.rate = v.parse().expect("--rate"),
            "--timeout" => a.timeout = v.parse().expect("--timeout"),
            other => panic!("unknown argument {other}"),
        }
        i += 2;
    }
    a
}

fn split_name(fq: &str) -> (String, String) {
    match fq.rfind('/') {
        Some(0) | None => ("/".to_string(), fq.trim_start_matches('/').to_string()),
        Some(k) => (fq[..k].to_string(), fq[k + 1..].to_string()),
    }
}

fn main() {
    let args = parse_args();
    let qos = QosProfile::default()
        .reliability_reliable(WhenFull::Block)
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth: 10 });

    let context = Context::with_options(ContextOptions::new().domain_id(args.domain))
        .expect("context");
    let mut node = context
        .new_node(NodeName::new("/", "rust_interop_peer").unwrap(), NodeOptions::new())
        .expect("node");
    let spinner = node.spinner().expect("spinner");
    std::thread::spawn(move || futures::executor::block_on(spinner.spin()));
    let events = node.status_receiver().expect("status receiver");

    let cloud_type = MessageTypeName::new("sensor_msgs", "PointCloud2");
    let (sub_ns, sub_base) = split_name(&args.sub);
    let (pub_ns, pub_base) = split_name(&args.publ);
    let sub_topic = node
        .create_topic(&Name::new(&sub_ns, &sub_base).unwrap(), cloud_type.clone(), &qos)
        .expect("sub topic");
    let pub_topic = node
        .create_topic(&Name::new(&pub_ns, &pub_base).unwrap(), cloud_type, &qos)
        .expect("pub topic");
    let subscription = node
        .create_subscription::<PointCloud2>(&sub_topic, Some(qos.clone()))
        .expect("subscription");
    let publisher = node
        .create_publisher::<PointCloud2>(&pub_topic, Some(qos.clone()))
        .expect("publisher");
    println!("{{\"event\":\"ready\",\"domain\":{}}}", args.domain);

    let start = Instant::now();
    let deadline = start + Duration::from_secs_f64(args.timeout);
    let period = Duration::from_secs_f64(1.0 / args.rate);
    let mut next_tx: Option<Instant> = None;
    let mut sent = 0usize;
    let mut received = 0usize;
    let mut nodes: BTreeSet<String> = BTreeSet::new();

    while Instant::now() < deadline && received < args.count {
        while let Ok(ev) = events.try_recv() {
            if let NodeEvent::ParticipantEntities(info) = ev {
                for n in info.nodes() {
                    if nodes.insert(n.fully_qualified_name()) {
                        println!(
                            "{{\"event\":\"node\",\"fqn\":\"{}\"}}",
                            n.fully_qualified_name()
                        );
                    }
                }
            }
        }
        loop {
            match subscription.take() {
                Ok(Some((msg, _info))) => {
                    received += 1;
                    println!(
                        "{{\"event\":\"rx\",\"seq\":{},\"stamp_ns\":{},\"frame_id\":\"{}\",\
                         \"width\":{},\"bytes\":{},\"crc32\":{}}}",
                        received - 1,
                        msg.header.stamp.sec as i64 * 1_000_000_000 + msg.header.stamp.nanosec as i64,
                        msg.header.frame_id,
                        msg.width,
                        msg.data.len(),
                        crc32fast::hash(&msg.data)
                    );
                }
                Ok(None) => break,
                Err(e) => {
                    println!("{{\"event\":\"error\",\"what\":\"{e:?}\"}}");
                    break;
                }
            }
        }
        if sent < args.count {
            if next_tx.is_none() && publisher.get_subscription_count(&node) > 0 {
                // matched: give the reader's side a moment to finish matching us too
                next_tx = Some(Instant::now() + Duration::from_millis(500));
            }
            if let Some(t) = next_tx {
                if Instant::now() >= t {
                    let stamp_ns = 1_000_000_000i64 * 100 + sent as i64 * 100_000_000;
                    let cloud = fill_cloud(sent as u32, args.points, stamp_ns);
                    let crc = crc32fast::hash(&cloud.data);
                    let bytes = cloud.data.len();
                    match publisher.publish(cloud) {
                        Ok(()) => println!(
                            "{{\"event\":\"tx\",\"seq\":{sent},\"stamp_ns\":{stamp_ns},\
                             \"bytes\":{bytes},\"crc32\":{crc}}}"
                        ),
                        Err(e) => println!("{{\"event\":\"error\",\"what\":\"publish {e:?}\"}}"),
                    }
                    sent += 1;
                    next_tx = Some(t + period);
                }
            }
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    println!(
        "{{\"event\":\"done\",\"sent\":{sent},\"received\":{received},\"nodes\":{},\
         \"elapsed_s\":{:.3}}}",
        nodes.len(),
        start.elapsed().as_secs_f64()
    );
}
