use zenoh::Wait;
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let listen = args[1] == "pub";
    let s = magpipe_zenoh::open_session(magpipe_zenoh::Mode::Peer, "tcp/127.0.0.1:7471", listen).unwrap();
    if listen {
        let p = s.declare_publisher("t/data").wait().unwrap();
        for i in 0..100u64 {
            p.put(i.to_le_bytes().to_vec()).wait().unwrap();
            std::thread::sleep(std::time::Duration::from_millis(100));
        }
    } else {
        let sub = s.declare_subscriber("t/data").wait().unwrap();
        for _ in 0..50 {
            match sub.recv_timeout(std::time::Duration::from_millis(200)) {
                Ok(Some(x)) => println!("got {:?}", x.payload().to_bytes()),
                Ok(None) => println!("none"),
                Err(e) => println!("err {e}"),
            }
        }
    }
}
