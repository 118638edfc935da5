use super::*;

#[test]
fn sim_round_trips_through_toml() {
    let c = Config::sim(4);
    let text = c.to_toml().unwrap();
    let back = Config::from_str_with_origin(&text, "<sim>").unwrap();
    assert_eq!(back, c);
}
