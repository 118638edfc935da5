//! Bearer tokens: when radiod has a token, every call to a radiod service carries
//! `authorization: Bearer <token>`, else UNAUTHENTICATED. The health service and reflection
//! are outside (they are not wrapped), so probes and `grpcurl list` work without one.
//! Emergency stop needs a token like everything else (an unauthenticated stop would let anyone
//! on the network ground the fleet); it never needs a lease.

use std::sync::Arc;

use tonic::service::Interceptor;
use tonic::{Request, Status};

/// The interceptor on every radiod service.
#[derive(Debug, Clone, Default)]
pub struct Auth {
    token: Option<Arc<str>>,
}

impl Auth {
    pub fn new(token: Option<&str>) -> Auth {
        Auth {
            token: token.filter(|t| !t.is_empty()).map(Arc::from),
        }
    }

    pub fn required(&self) -> bool {
        self.token.is_some()
    }

    /// Check one request's metadata.
    pub fn check<T>(&self, req: &Request<T>) -> Result<(), Status> {
        let Some(want) = &self.token else {
            return Ok(());
        };
        let Some(got) = req.metadata().get("authorization") else {
            return Err(Status::unauthenticated(
                "this radiod requires a token: send `authorization: Bearer <token>` \
                 (crazyctl --token, or RADIOD_TOKEN)",
            ));
        };
        let got = got.as_bytes();
        let presented = got
            .strip_prefix(b"Bearer ")
            .or_else(|| got.strip_prefix(b"bearer "))
            .unwrap_or(b"");
        if constant_time_eq(presented, want.as_bytes()) {
            Ok(())
        } else {
            Err(Status::unauthenticated("the token is not valid"))
        }
    }
}

impl Interceptor for Auth {
    fn call(&mut self, req: Request<()>) -> Result<Request<()>, Status> {
        self.check(&req)?;
        Ok(req)
    }
}

/// Compare without an early exit, so the time taken says nothing about the token.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    let mut diff = a.len() ^ b.len();
    for (i, x) in a.iter().enumerate() {
        let y = b.get(i % b.len().max(1)).copied().unwrap_or(0);
        diff |= usize::from(x ^ y);
    }
    diff == 0
}

#[cfg(test)]
mod tests {
    use super::*;

    fn req(h: Option<&str>) -> Request<()> {
        let mut r = Request::new(());
        if let Some(h) = h {
            r.metadata_mut().insert("authorization", h.parse().unwrap());
        }
        r
    }

    #[test]
    fn tokens_are_checked() {
        let a = Auth::new(Some("s3cret"));
        assert!(a.check(&req(Some("Bearer s3cret"))).is_ok());
        for bad in [
            None,
            Some("Bearer nope"),
            Some("s3cret"),
            Some("Bearer s3cre"),
            Some("Bearer s3cretx"),
        ] {
            let e = a.check(&req(bad)).unwrap_err();
            assert_eq!(e.code(), tonic::Code::Unauthenticated, "{bad:?}");
        }
        assert!(Auth::new(None).check(&req(None)).is_ok());
        assert!(!Auth::new(Some("")).required());
    }
}
