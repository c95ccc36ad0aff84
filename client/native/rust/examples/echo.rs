//! A Zenoh echo that answers like a csm server, with no table behind it: the floor of a native round trip.
//! Usage: echo ENDPOINT ROBOT DOF. Replies to csm/ROBOT/info with {"dof", "checksum"} and to any other query
//! with a torque reply of DOF zeros, the size of a real one. Runs until its stdin closes.

use std::io::Read;

use zenoh::Wait;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let (endpoint, robot, dof) = (&args[1], &args[2], args[3].parse::<usize>().expect("DOF"));
    let mut conf = zenoh::Config::default();
    conf.insert_json5("mode", "\"peer\"").unwrap();
    conf.insert_json5("listen/endpoints", &format!("[\"{endpoint}\"]"))
        .unwrap();
    conf.insert_json5("scouting/multicast/enabled", "false")
        .unwrap();
    let session = zenoh::open(conf).wait().expect("session");
    let checksum = format!("sha256:{}", "0".repeat(64));
    let info = format!("{{\"dof\": {dof}, \"checksum\": \"{checksum}\"}}");
    let mut reply = vec![checksum.len() as u8];
    reply.extend_from_slice(checksum.as_bytes());
    reply.push(dof as u8);
    reply.extend(std::iter::repeat(0u8).take(8 * dof));
    let key = format!("csm/{robot}/**");
    let queryable = session
        .declare_queryable(&key)
        .callback(move |query| {
            let body = if query.key_expr().as_str().ends_with("/info") {
                info.clone().into_bytes()
            } else {
                reply.clone()
            };
            let _ = query.reply(query.key_expr().clone(), body).wait();
        })
        .wait()
        .expect("queryable");
    println!("ready");
    let _ = std::io::stdin().read(&mut [0u8; 1]);
    let _ = queryable.undeclare().wait();
    let _ = session.close().wait();
}
