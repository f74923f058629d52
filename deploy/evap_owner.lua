-- The owner of a /sessions/<id>/... request, as the replicas compute it
-- (service/cluster/ownership.py): among the servers of a backend that are up, the one whose
-- name (= its EVAP_REPLICA_ID) has the highest first 8 bytes of BLAKE2b-512("<id>/<name>");
-- ties go to the greater name. Loaded by deploy/haproxy.cfg as the fetch lua.evap_owner.
--
-- HAProxy's view of who is up (its /readyz checks) and the replicas' view (Zenoh liveliness)
-- can differ for a moment; a request that reaches a replica that is not the owner then is
-- forwarded by that replica, so this only decides how often forwarding is needed.

local function is_up(server)
  local status = server:get_stats().status or ""
  return status:sub(1, 2) == "UP" or status == "no check"
end

core.register_fetches("evap_owner", function(txn, backend_name)
  local sid = txn.sf:path():match("^/sessions/([A-Za-z0-9_.%-]+)")
  local backend = core.backends[backend_name]
  if sid == nil or backend == nil then
    return nil
  end
  local best, best_score = nil, nil
  for name, server in pairs(backend.servers) do
    if is_up(server) then
      -- Hex of the first 8 bytes: a plain string comparison orders it as the number.
      local score = txn.c:hex(txn.c:digest(sid .. "/" .. name, "blake2b512")):sub(1, 16)
      if best == nil or score > best_score or (score == best_score and name > best) then
        best, best_score = name, score
      end
    end
  end
  return best
end)
