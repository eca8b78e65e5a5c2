//! Request-response services of a run: a [`Server`] that answers every waiting request when
//! its owner polls it (never blocking), and a [`Client`] that asks once and waits a bounded
//! time for the answer. `uav-stack param` is the client, the process that owns a live key the
//! server.

use core::fmt;
use std::time::{Duration, Instant};

use iceoryx2::node::Node;
use iceoryx2::port::client::Client as IoxClient;
use iceoryx2::port::server::Server as IoxServer;
use iceoryx2::prelude::{ZeroCopySend, ipc};
use iceoryx2::service::builder::request_response::{
    RequestResponseCreateError as C, RequestResponseOpenError as O,
    RequestResponseOpenOrCreateError as E,
};
use iceoryx2::service::port_factory::request_response::PortFactory;

use super::{Attempt, Ipc, IpcError, open_with_retries, service_name};

/// Servers of a service at once: the owner, and a restarted owner beside a dead one not yet
/// cleaned.
const MAX_SERVERS: usize = 2;
/// Clients at once: a few terminals asking together.
const MAX_CLIENTS: usize = 8;
/// Nodes: the owner (twice, across a restart), the clients, the supervisor's cleanup.
const MAX_NODES: usize = 16;

type Factory<Req, Resp> = PortFactory<ipc::Service, Req, (), Resp, ()>;

fn open<Req, Resp>(node: &Node<ipc::Service>, name: &str) -> Result<Factory<Req, Resp>, IpcError>
where
    Req: fmt::Debug + Copy + ZeroCopySend + 'static,
    Resp: fmt::Debug + Copy + ZeroCopySend + 'static,
{
    let sname = service_name(name)?;
    let open = || {
        node.service_builder(&sname)
            .request_response::<Req, Resp>()
            .max_servers(MAX_SERVERS)
            .max_clients(MAX_CLIENTS)
            .max_nodes(MAX_NODES)
            .max_active_requests_per_client(1)
            .max_response_buffer_size(1)
            .open_or_create()
    };
    let classify = |e: &E| match e {
        E::RequestResponseOpenError(
            o @ (O::IncompatibleRequestOrResponseType
            | O::IncompatibleAttributes
            | O::IncompatibleMessagingPattern
            | O::DoesNotSupportRequestedAmountOfServers
            | O::DoesNotSupportRequestedAmountOfClients
            | O::DoesNotSupportRequestedAmountOfNodes),
        ) => Attempt::Incompatible(format!("{o:?}")),
        E::SystemInFlux
        | E::RequestResponseOpenError(
            O::DoesNotExist | O::HangsInCreation | O::ServiceInCorruptedState,
        )
        | E::RequestResponseCreateError(
            C::AlreadyExists | C::IsBeingCreatedByAnotherInstance | C::ServiceInCorruptedState,
        ) => Attempt::Retry,
        _ => Attempt::Fail,
    };
    open_with_retries(node, name, open, classify)
}

/// The answering side of service `name`.
pub struct Server<
    Req: fmt::Debug + Copy + ZeroCopySend + 'static,
    Resp: fmt::Debug + Copy + ZeroCopySend + 'static,
> {
    port: IoxServer<ipc::Service, Req, (), Resp, ()>,
    name: String,
}

impl<Req, Resp> Server<Req, Resp>
where
    Req: fmt::Debug + Copy + ZeroCopySend + 'static,
    Resp: fmt::Debug + Copy + ZeroCopySend + 'static,
{
    /// Answers every request waiting now with `answer`, without blocking; returns how many.
    pub fn answer_each(&mut self, mut answer: impl FnMut(&Req) -> Resp) -> Result<usize, IpcError> {
        let mut n = 0;
        loop {
            let request = self.port.receive().map_err(|e| IpcError::Receive {
                service: self.name.clone(),
                detail: format!("{e:?}"),
            })?;
            let Some(active) = request else {
                return Ok(n);
            };
            let reply = answer(active.payload());
            // A client that gave up before the answer is not our failure.
            let _ = active.send_copy(reply);
            n += 1;
        }
    }
}

/// The asking side of service `name`.
pub struct Client<
    Req: fmt::Debug + Copy + ZeroCopySend + 'static,
    Resp: fmt::Debug + Copy + ZeroCopySend + 'static,
> {
    port: IoxClient<ipc::Service, Req, (), Resp, ()>,
    name: String,
}

impl<Req, Resp> Client<Req, Resp>
where
    Req: fmt::Debug + Copy + ZeroCopySend + 'static,
    Resp: fmt::Debug + Copy + ZeroCopySend + 'static,
{
    /// Sends `request` and waits up to `timeout` for its answer (polling every millisecond);
    /// `Ok(None)` if no server answered in that time.
    pub fn call(&self, request: Req, timeout: Duration) -> Result<Option<Resp>, IpcError> {
        let send_err = |e: String| IpcError::Send {
            service: self.name.clone(),
            detail: e,
        };
        let start = Instant::now();
        loop {
            let pending = self
                .port
                .send_copy(request)
                .map_err(|e| send_err(format!("{e:?}")))?;
            // A request sent before the server saw this client reaches nobody: send again.
            while pending.number_of_server_connections() > 0 {
                match pending.receive() {
                    Ok(Some(r)) => return Ok(Some(*r.payload())),
                    Ok(None) => {}
                    Err(e) => {
                        return Err(IpcError::Receive {
                            service: self.name.clone(),
                            detail: format!("{e:?}"),
                        });
                    }
                }
                if start.elapsed() >= timeout {
                    return Ok(None);
                }
                std::thread::sleep(Duration::from_millis(1));
            }
            if start.elapsed() >= timeout {
                return Ok(None);
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

impl Ipc {
    /// The server of request-response service `name` of this run.
    pub fn server<Req, Resp>(&self, name: &str) -> Result<Server<Req, Resp>, IpcError>
    where
        Req: fmt::Debug + Copy + ZeroCopySend + 'static,
        Resp: fmt::Debug + Copy + ZeroCopySend + 'static,
    {
        let port = open::<Req, Resp>(&self.node, name)?
            .server_builder()
            .create()
            .map_err(|e| IpcError::Port {
                service: name.to_string(),
                detail: format!("server: {e:?}"),
            })?;
        Ok(Server {
            port,
            name: name.to_string(),
        })
    }

    /// A client of request-response service `name` of this run.
    pub fn client<Req, Resp>(&self, name: &str) -> Result<Client<Req, Resp>, IpcError>
    where
        Req: fmt::Debug + Copy + ZeroCopySend + 'static,
        Resp: fmt::Debug + Copy + ZeroCopySend + 'static,
    {
        let port = open::<Req, Resp>(&self.node, name)?
            .client_builder()
            .create()
            .map_err(|e| IpcError::Port {
                service: name.to_string(),
                detail: format!("client: {e:?}"),
            })?;
        Ok(Client {
            port,
            name: name.to_string(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ipc::teardown;

    #[test]
    fn a_request_is_answered_when_the_server_polls_and_nobody_answers_without_one() {
        let run = format!("rr{}", std::process::id() % 100_000);
        teardown(&run);
        let owner = Ipc::new(&run, "owner").unwrap();
        let mut server = owner.server::<u64, u64>("double").unwrap();
        let id = run.clone();
        let asker = std::thread::spawn(move || {
            let ipc = Ipc::new(&id, "asker").unwrap();
            let client = ipc.client::<u64, u64>("double").unwrap();
            client.call(21, Duration::from_secs(20)).unwrap()
        });
        let start = Instant::now();
        let mut answered = 0;
        while answered == 0 {
            answered = server.answer_each(|x| 2 * x).unwrap();
            assert!(start.elapsed() < Duration::from_secs(20), "no request came");
            std::thread::sleep(Duration::from_millis(1));
        }
        assert_eq!(asker.join().unwrap(), Some(42));
        assert_eq!(
            server.answer_each(|x| 2 * x).unwrap(),
            0,
            "nothing left waiting"
        );
        drop(server);
        let client = owner.client::<u64, u64>("double").unwrap();
        assert_eq!(client.call(1, Duration::from_millis(50)).unwrap(), None);
        drop((client, owner));
        teardown(&run);
    }
}
