# deploy/zenoh/router.json5, verbatim (tests/deploy holds them equal).
apiVersion: v1
kind: ConfigMap
metadata:
  name: irvs-zenoh-config
  labels:
    app.kubernetes.io/part-of: irvs
data:
  router.json5: |
    // The Zenoh router between irvs-service replicas and their clients (sims, robots, controllers).
    // Used as is by deploy/compose.yaml and, as a ConfigMap, by deploy/k8s/zenoh-router.yaml;
    // tests/deploy opens a router from this very file on loopback and routes a query through it.
    {
      mode: "router",
      // Services and clients connect here: tcp/<router>:7447.
      listen: {
        endpoints: ["tcp/[::]:7447"],
      },
      scouting: {
        // Containers and pods rarely carry UDP multicast; every peer is told the router's endpoint instead.
        multicast: {
          enabled: false,
        },
        // Peers learn of each other through the router, so a sim may also reach a replica directly.
        gossip: {
          enabled: true,
        },
      },
    }
