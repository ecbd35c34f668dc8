# The Zenoh router: service replicas, sims and robots all connect to tcp/irvs-zenoh-router:7447.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: irvs-zenoh-router
  labels:
    app.kubernetes.io/name: irvs-zenoh-router
    app.kubernetes.io/part-of: irvs
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: irvs-zenoh-router
  template:
    metadata:
      labels:
        app.kubernetes.io/name: irvs-zenoh-router
        app.kubernetes.io/part-of: irvs
    spec:
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: zenohd
          # Keep the router's release in step with the eclipse-zenoh pin of the service image.
          image: eclipse/zenoh:1.10.2
          imagePullPolicy: IfNotPresent
          args: ["-c", "/etc/zenoh/router.json5"]
          env:
            # The root filesystem is read-only; anything zenohd keeps goes to the emptyDir.
            - name: HOME
              value: /tmp
          ports:
            - name: zenoh
              containerPort: 7447
              protocol: TCP
          readinessProbe:
            tcpSocket:
              port: zenoh
            periodSeconds: 5
          livenessProbe:
            tcpSocket:
              port: zenoh
            periodSeconds: 10
            failureThreshold: 3
          resources:
            requests:
              cpu: 100m
              memory: 64Mi
            limits:
              cpu: "1"
              memory: 256Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            runAsNonRoot: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: config
              mountPath: /etc/zenoh
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: config
          configMap:
            name: irvs-zenoh-config
        - name: tmp
          emptyDir:
            sizeLimit: 16Mi
---
apiVersion: v1
kind: Service
metadata:
  name: irvs-zenoh-router
  labels:
    app.kubernetes.io/name: irvs-zenoh-router
    app.kubernetes.io/part-of: irvs
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: irvs-zenoh-router
  ports:
    - name: zenoh
      port: 7447
      targetPort: zenoh
      protocol: TCP
